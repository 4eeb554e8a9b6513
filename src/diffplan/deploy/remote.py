"""A remote planner that is just another planner, and the planner server it talks to.

``RemotePlanner`` implements the Planner interface by forwarding ``initialize`` (with the map
inline, once per scenario) and ``compute_trajectory`` to a :class:`PlannerServer` in another
process over the same Cyclone DDS middleware, and waits for each reply with a timeout. Inputs and
outputs travel as float64 without loss, so a deterministic planner scores the same remotely as
locally.

- ``--option planner=NAME`` (and ``checkpoint=DIR``; other keys are passed on as the remote
  planner's own options): the first RemotePlanner of a process starts a server for that planner
  in a child process under a private namespace and reuses it for the next scenarios. It stops at
  ``close_servers()`` / interpreter exit, and by itself when its parent process dies.
- ``--option endpoint=DOMAIN/NAMESPACE``: connect to a server started separately with
  ``python -m diffplan.deploy.remote --planner NAME --namespace NAMESPACE [--domain DOMAIN]``.
- ``timeout_s`` (default ``DeployConfig.reply_timeout_s``) bounds each step and ``init_timeout_s``
  (default 120 s) the server start plus initialisation. A step that times out raises
  :class:`RemotePlannerError`, which the evaluator records as a planner failure. A failed
  initialisation is raised by the first ``compute_trajectory`` for the same reason (the
  evaluator records failures of that call only).
"""

from __future__ import annotations

import argparse
import atexit
import itertools
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from diffplan.deploy import messages as msg
from diffplan.deploy.config import DeployConfig
from diffplan.deploy.dds import REQUEST_QOS, Bus
from diffplan.errors import DiffplanError
from diffplan.evaluation.planners import PLANNERS, PlannerSpec, build_planner
from diffplan.planning.interface import Planner, PlannerError, PlannerInitialization, PlannerInput, Trajectory
from diffplan.scenario.datatypes import AgentTracks, Metadata, Scenario

log = logging.getLogger("diffplan.deploy.remote")

_REMOTE_KEYS = ("planner", "checkpoint", "endpoint", "timeout_s", "init_timeout_s")


class RemotePlannerError(RuntimeError):
    """The remote planner did not answer in time, failed, or could not be started."""


@dataclass(frozen=True)
class Endpoint:
    domain_id: int
    namespace: str

    @staticmethod
    def parse(text: str) -> Endpoint:
        domain, sep, ns = text.partition("/")
        if not sep or not domain.isdigit() or not ns:
            raise DiffplanError(f"endpoint {text!r}: expected DOMAIN/NAMESPACE, e.g. 0/my_planner")
        return Endpoint(int(domain), ns)

    def config(self) -> DeployConfig:
        return DeployConfig(domain_id=self.domain_id, namespace=self.namespace)


# ---------------------------------------------------------------------------------------- client


class _Channel:
    """The client side of one server, shared by the RemotePlanners of a process (calls are serialised)."""

    def __init__(self, cfg: DeployConfig) -> None:
        bus = self.bus = Bus(cfg)
        self.init_out = bus.outbox("remote_init", msg.PlannerInitMsg, REQUEST_QOS)
        self.step_out = bus.outbox("remote_step", msg.PlannerStepMsg, REQUEST_QOS)
        self.control_out = bus.outbox("remote_control", msg.PlannerControlMsg, REQUEST_QOS)
        self.reply_in = bus.inbox("remote_reply", msg.PlannerReplyMsg, msg.decode_reply, REQUEST_QOS)
        self._lock = threading.Lock()
        self._ids = itertools.count(1)

    def connected(self) -> bool:
        outs = (self.init_out, self.step_out, self.control_out)
        return all(o.matched() for o in outs) and self.reply_in.matched() > 0

    def wait_connected(self, timeout_s: float, alive: Callable[[], str | None]) -> None:
        end = time.monotonic() + timeout_s
        while not self.connected():
            if (dead := alive()) is not None:
                raise RemotePlannerError(dead)
            if time.monotonic() > end:
                raise RemotePlannerError(f"no planner server on {self.bus.cfg.namespace!r} within {timeout_s:g} s")
            time.sleep(0.02)

    def call(self, client: str, send: Callable[[int], object], timeout_s: float) -> msg.Reply:
        """Send one request and wait for its reply (replies to anyone else are not ours: skipped)."""
        with self._lock:
            rid = next(self._ids)
            send(rid)
            end = time.monotonic() + timeout_s
            while (left := end - time.monotonic()) > 0:
                self.bus.wait(min(left, 0.05))
                for r in self.reply_in.poll():
                    if r.client == client and r.request_id == rid:
                        return r
            raise RemotePlannerError(f"no reply from the planner server within {timeout_s:g} s")


_channels: dict[tuple[int, str], _Channel] = {}
_servers: dict[tuple[str, str | None, tuple[tuple[str, str], ...]], tuple[subprocess.Popen[bytes], str]] = {}


def _channel(cfg: DeployConfig) -> _Channel:
    key = (cfg.domain_id, cfg.namespace)
    if key not in _channels:
        _channels[key] = _Channel(cfg)
    return _channels[key]


def start_server(spec: PlannerSpec, domain_id: int = 0) -> tuple[subprocess.Popen[bytes], str]:
    """This process's server for ``spec`` (started on first use): the process and its namespace."""
    key = (spec.name, spec.checkpoint, spec.options)
    if key in _servers and _servers[key][0].poll() is None:
        return _servers[key]
    ns = f"remote_{os.getpid()}_{secrets.token_hex(4)}"
    argv = [sys.executable, "-m", "diffplan.deploy.remote", "--planner", spec.name, "--namespace", ns,
            "--domain", str(domain_id), "--watch-parent"]
    if spec.checkpoint:
        argv += ["--checkpoint", spec.checkpoint]
    for k, v in spec.options:
        argv += ["--option", f"{k}={v}"]
    _servers[key] = (subprocess.Popen(argv, stdin=subprocess.DEVNULL), ns)
    return _servers[key]


def close_servers(timeout_s: float = 5.0) -> None:
    """Stop every server this process started (SIGTERM, then SIGKILL after ``timeout_s``)."""
    for proc, _ in _servers.values():
        if proc.poll() is None:
            proc.terminate()
    for proc, _ in _servers.values():
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    _servers.clear()


atexit.register(close_servers)


class RemotePlanner(Planner):
    def __init__(self, channel: _Channel, timeout_s: float, init_timeout_s: float, label: str,
                 process: subprocess.Popen[bytes] | None = None) -> None:
        self.name = f"remote:{label}"
        self._channel = channel
        self._timeout = timeout_s
        self._init_timeout = init_timeout_s
        self._process = process
        self._client = secrets.token_hex(8)
        self._error = ""

    @classmethod
    def from_options(cls, options: Mapping[str, str]) -> RemotePlanner:
        """``planner=NAME`` starts (once per process) a server; ``endpoint=DOMAIN/NS`` joins one."""
        timeout = float(options.get("timeout_s", DeployConfig().reply_timeout_s))
        init_timeout = float(options.get("init_timeout_s", 120.0))
        if "endpoint" in options:
            ep = Endpoint.parse(options["endpoint"])
            return cls(_channel(ep.config()), timeout, init_timeout, options.get("planner", ep.namespace))
        name = options.get("planner")
        if not name:
            raise DiffplanError("--planner remote needs --option planner=NAME (or --option endpoint=DOMAIN/NS)")
        if name not in PLANNERS or name == "remote":
            known = ", ".join(p for p in PLANNERS if p != "remote")
            raise DiffplanError(f"remote planner {name!r}: unknown; known: {known}")
        forwarded = tuple((k, v) for k, v in options.items() if k not in _REMOTE_KEYS)
        proc, ns = start_server(PlannerSpec(name, options.get("checkpoint"), forwarded))
        return cls(_channel(DeployConfig(namespace=ns)), timeout, init_timeout, name, proc)

    def _alive(self) -> str | None:
        if self._process is not None and self._process.poll() is not None:
            return f"the planner server exited with code {self._process.returncode}"
        return None

    def initialize(self, init: PlannerInitialization) -> None:
        self._error = ""
        ch = self._channel
        try:
            ch.wait_connected(self._init_timeout, self._alive)
            reply = ch.call(self._client, lambda rid: ch.init_out.write(
                msg.encode_init(ch.init_out.next_meta(), self._client, rid, init)), self._init_timeout)
        except RemotePlannerError as exc:
            self._error = f"initialisation failed: {exc}"
            return
        if reply.status != msg.ReplyStatus.OK:
            self._error = f"initialisation failed: {reply.detail}"

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        if self._error:
            raise RemotePlannerError(self._error)
        ch = self._channel
        if (dead := self._alive()) is not None:
            raise RemotePlannerError(dead)
        reply = ch.call(self._client, lambda rid: ch.step_out.write(
            msg.encode_step(ch.step_out.next_meta(), self._client, rid, inp)), self._timeout)
        if reply.status == msg.ReplyStatus.UNUSABLE:
            raise PlannerError(reply.detail)
        if reply.status != msg.ReplyStatus.OK or reply.trajectory is None:
            raise RemotePlannerError(reply.detail or "the server sent no trajectory")
        return reply.trajectory

    def close(self) -> None:
        """Drop this client's planner on the server (the server itself stays for the next scenario)."""
        ch = self._channel
        if self._alive() is None and ch.connected():
            try:
                ch.call(self._client, lambda rid: ch.control_out.write(
                    msg.encode_control(ch.control_out.next_meta(), self._client, rid, msg.Command.CLOSE)), 2.0)
            except RemotePlannerError as exc:
                log.warning("closing the remote planner: %s", exc)


# ---------------------------------------------------------------------------------------- server


def _map_scenario(init: PlannerInitialization) -> Scenario:
    """The scenario a remote planner is built for: map and route only (no log, no ego track)."""
    empty = np.zeros((0, 0))
    tracks = AgentTracks(ids=np.zeros(0, dtype=str), types=np.zeros(0, np.int8), x=empty, y=empty, heading=empty,
                         vx=empty, vy=empty, length=empty, width=empty, valid=np.zeros((0, 0), bool))
    return Scenario(id=init.scenario_id, timestamps=np.zeros(0), tracks=tracks, map=init.map,
                    metadata=Metadata(source="remote", recording=init.scenario_id), route=init.route)


class PlannerServer:
    """Serves one planner per client: INIT builds and initialises it, STEP plans, CLOSE drops it."""

    def __init__(self, bus: Bus, spec: PlannerSpec, stop: Callable[[], bool] = lambda: False,
                 watch_parent: bool = False) -> None:
        self.bus = bus
        self.spec = spec
        self.stop = stop
        self._parent = os.getppid() if watch_parent else None
        self.init_in = bus.inbox("remote_init", msg.PlannerInitMsg, msg.decode_init, REQUEST_QOS)
        self.step_in = bus.inbox("remote_step", msg.PlannerStepMsg, msg.decode_step, REQUEST_QOS)
        self.control_in = bus.inbox("remote_control", msg.PlannerControlMsg, msg.decode_control, REQUEST_QOS)
        self.reply_out = bus.outbox("remote_reply", msg.PlannerReplyMsg, REQUEST_QOS)
        self.planners: dict[str, Planner] = {}
        self._shutdown = False

    def _reply(self, client: str, rid: int, status: msg.ReplyStatus, detail: str = "",
               trajectory: Trajectory | None = None) -> None:
        self.reply_out.write(msg.encode_reply(self.reply_out.next_meta(), client, rid, status, detail, trajectory))

    def _init(self, req: msg.InitRequest) -> None:
        old = self.planners.pop(req.client, None)
        if old is not None:
            old.close()
        try:
            planner = build_planner(self.spec, _map_scenario(req.init))
            planner.initialize(req.init)
        except Exception as exc:  # reported to the client, which fails its scenario
            self._reply(req.client, req.request_id, msg.ReplyStatus.ERROR, f"{type(exc).__name__}: {exc}")
            return
        self.planners[req.client] = planner
        self._reply(req.client, req.request_id, msg.ReplyStatus.OK)

    def _step(self, req: msg.StepRequest) -> None:
        planner = self.planners.get(req.client)
        if planner is None:
            self._reply(req.client, req.request_id, msg.ReplyStatus.ERROR, "no initialised planner for this client")
            return
        try:
            traj = planner.compute_trajectory(req.inp).validate()
        except PlannerError as exc:
            self._reply(req.client, req.request_id, msg.ReplyStatus.UNUSABLE, str(exc))
            return
        except Exception as exc:
            self._reply(req.client, req.request_id, msg.ReplyStatus.ERROR, f"{type(exc).__name__}: {exc}")
            return
        self._reply(req.client, req.request_id, msg.ReplyStatus.OK, trajectory=traj)

    def _control(self, req: msg.ControlRequest) -> None:
        planner = self.planners.pop(req.client, None)
        if planner is not None:
            planner.close()
        self._shutdown = req.command == msg.Command.SHUTDOWN
        self._reply(req.client, req.request_id, msg.ReplyStatus.OK)

    def serve(self) -> None:
        """Answer requests until SHUTDOWN, ``stop()``, or (when watching) the parent's death."""
        while not (self._shutdown or self.stop() or (self._parent is not None and os.getppid() != self._parent)):
            self.bus.wait(0.1)
            for init in self.init_in.poll():
                self._init(init)
            for step in self.step_in.poll():
                self._step(step)
            for ctl in self.control_in.poll():
                self._control(ctl)
        for planner in self.planners.values():
            planner.close()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffplan.deploy.remote", description="serve a planner over DDS")
    p.add_argument("--planner", required=True)
    p.add_argument("--checkpoint")
    p.add_argument("--option", action="append", default=[], help="planner option KEY=VALUE (repeatable)")
    p.add_argument("--namespace", required=True)
    p.add_argument("--domain", type=int, default=0)
    p.add_argument("--watch-parent", action="store_true", help="exit when the parent process dies")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s planner-server %(levelname)s %(message)s")
    if args.planner not in PLANNERS or args.planner == "remote":
        p.error(f"unknown planner {args.planner!r}")
    options = tuple((k, v) for k, _, v in (o.partition("=") for o in args.option))
    stopped: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, _f: stopped.append(s))
    spec = PlannerSpec(args.planner, args.checkpoint, options)
    PlannerServer(Bus(Endpoint(args.domain, args.namespace).config()), spec, lambda: bool(stopped),
                  args.watch_parent).serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
