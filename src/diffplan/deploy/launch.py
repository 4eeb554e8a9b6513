"""Start the deployment nodes as separate OS processes, watch them, and shut them down cleanly.

A :class:`NodeSpec` names a node and its command line. The :class:`Launcher` starts each node
(stdout and stderr appended to ``<log_dir>/<name>.log``), restarts a node marked ``respawn``
when it fails (non-zero exit or a signal) while the main node runs (up to ``max_respawns``), and
treats the failure of any other node as a failure of the launch; a node that exits with 0 has
chosen to stop and is left stopped. ``run_until`` waits for the main node (the world) to exit,
then stops the others: SIGTERM, and SIGKILL after a grace period; every process it started is
reaped before it returns, so none is left behind. The LLM node is one more NodeSpec with
``respawn=True``, like the planner.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

log = logging.getLogger("diffplan.deploy.launch")

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class NodeSpec:
    """A node process: ``python -m <module> <args>``."""

    name: str
    module: str
    args: tuple[str, ...] = ()
    respawn: bool = False
    max_respawns: int = 3

    def argv(self) -> list[str]:
        return [sys.executable, "-m", self.module, *self.args]


@dataclass
class NodeRecord:
    spec: NodeSpec
    process: subprocess.Popen[bytes]
    pids: list[int] = field(default_factory=list)  #: every pid this node had (respawns included)
    respawns: int = 0
    returncode: int | None = None


@dataclass(frozen=True)
class LaunchResult:
    """How the launch ended: each node's last exit code, respawn counts, and any failure."""

    returncodes: dict[str, int | None]
    respawns: dict[str, int]
    failure: str
    pids: dict[str, list[int]]

    @property
    def ok(self) -> bool:
        return not self.failure


class Launcher:
    def __init__(self, log_dir: Path, env: dict[str, str] | None = None, grace_s: float = 5.0) -> None:
        self.log_dir = Path(log_dir)
        self.env = dict(os.environ if env is None else env)
        for var in _THREAD_VARS:  # one compute thread per node: nodes share the cores and must keep their rates
            self.env.setdefault(var, "1")
        self.grace_s = grace_s
        self.nodes: dict[str, NodeRecord] = {}

    def __enter__(self) -> Launcher:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.shutdown()

    def _spawn(self, spec: NodeSpec) -> subprocess.Popen[bytes]:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_dir / f"{spec.name}.log", "ab") as out:
            return subprocess.Popen(spec.argv(), stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    env=self.env)

    def start(self, spec: NodeSpec) -> int:
        """Start a node; returns its pid."""
        if spec.name in self.nodes and self.nodes[spec.name].process.poll() is None:
            raise RuntimeError(f"node {spec.name!r} is already running")
        proc = self._spawn(spec)
        rec = self.nodes.setdefault(spec.name, NodeRecord(spec, proc))
        rec.process, rec.returncode = proc, None
        rec.pids.append(proc.pid)
        log.info("started %s (pid %d)", spec.name, proc.pid)
        return proc.pid

    def pid(self, name: str) -> int | None:
        rec = self.nodes.get(name)
        return rec.process.pid if rec and rec.process.poll() is None else None

    def _check(self, main: str) -> str:
        """Respawn or record nodes that died while ``main`` runs; a failure message or ''."""
        for name, rec in self.nodes.items():
            if name == main or rec.process.poll() is None:
                continue
            rc = rec.process.returncode
            if rc == 0:  # it chose to stop (e.g. the world announced SHUTDOWN): neither a failure nor a restart
                rec.returncode = 0
                continue
            if rec.spec.respawn and rec.respawns < rec.spec.max_respawns:
                rec.respawns += 1
                log.warning("%s exited with %d; restarting it (%d/%d)", name, rc, rec.respawns, rec.spec.max_respawns)
                self.start(rec.spec)
                continue
            rec.returncode = rc
            return f"node {name!r} exited with code {rc} while {main!r} was running"
        return ""

    def run_until(self, main: str, timeout_s: float, poll_s: float = 0.1) -> LaunchResult:
        """Wait for ``main`` to exit (or a node to fail, or ``timeout_s``), then stop the rest."""
        end = time.monotonic() + timeout_s
        failure = ""
        try:
            while self.nodes[main].process.poll() is None:
                failure = self._check(main)
                if failure:
                    break
                if time.monotonic() > end:
                    failure = f"{main!r} did not finish within {timeout_s:g} s"
                    break
                time.sleep(poll_s)
        finally:
            self.shutdown()
        rc = self.nodes[main].returncode
        if not failure and rc != 0:
            failure = f"node {main!r} exited with code {rc}"
        return LaunchResult({n: r.returncode for n, r in self.nodes.items()},
                            {n: r.respawns for n, r in self.nodes.items()}, failure,
                            {n: list(r.pids) for n, r in self.nodes.items()})

    def shutdown(self) -> None:
        """SIGTERM every running node, SIGKILL those still running after the grace period, reap all."""
        live = [r for r in self.nodes.values() if r.process.poll() is None]
        for rec in live:
            rec.process.send_signal(signal.SIGTERM)
        end = time.monotonic() + self.grace_s
        for rec in live:
            try:
                rec.process.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s ignored SIGTERM for %.0f s; killing it", rec.spec.name, self.grace_s)
                rec.process.kill()
                rec.process.wait()
        for rec in self.nodes.values():
            rec.returncode = rec.process.wait()


def alive(pids: Sequence[int]) -> list[int]:
    """The pids among ``pids`` that still exist (zombies of our own children count as gone)."""
    out = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        except PermissionError:
            out.append(pid)
            continue
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    continue
        except OSError:
            continue
        out.append(pid)
    return out
