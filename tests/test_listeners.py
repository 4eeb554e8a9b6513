"""Every network listener the package opens is bound to loopback, checked from the sockets that
the process and its descendants hold: TCP sockets in LISTEN and every bound UDP socket.

Each check runs in a fresh interpreter, so that sockets other tests left in this process (a DDS
domain lives as long as its process) cannot hide or fake a result.
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import psutil
import pytest

LOOPBACK = {"127.0.0.1", "::1"}
ROOT = Path(__file__).resolve().parents[1]


def listeners(proc: psutil.Process | None = None) -> list[dict[str, Any]]:
    """The TCP listeners and bound UDP sockets of ``proc`` (default: this process) and of all its
    descendants: process, protocol, address and port of each."""
    proc = proc or psutil.Process()
    found = []
    for p in [proc, *proc.children(recursive=True)]:
        try:
            name, conns = p.name(), p.net_connections(kind="inet")
        except psutil.NoSuchProcess:  # ended between the listing and the look
            continue
        for c in conns:
            tcp = c.type == socket.SOCK_STREAM
            if not c.laddr or (tcp and c.status != psutil.CONN_LISTEN):
                continue
            found.append({"pid": p.pid, "name": name, "proto": "tcp" if tcp else "udp", "addr": c.laddr.ip,
                          "port": c.laddr.port})
    return found


def wide(found: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The sockets not bound to a loopback address."""
    return [s for s in found if s["addr"] not in LOOPBACK]


def _probe(code: str) -> dict[str, Any]:
    """Run ``code`` (it prints one JSON object last) in a fresh interpreter and read what it printed."""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env=os.environ | {"PYTHONPATH": str(ROOT)})
    if out.returncode != 0:  # not an AssertionError: the expected failure below is the assertion only
        raise RuntimeError(f"the probe failed:\n{out.stderr[-3000:]}")
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def during_evaluate() -> None:
    """Print the sockets seen, and the worker processes running, each time a result of
    ``evaluate(..., workers=2)`` on the hand-built scenes comes in (while the workers run)."""
    from diffplan.evaluation.planners import PlannerSpec
    from diffplan.evaluation.runner import evaluate
    from diffplan.sim.simulator import SimConfig
    from tests.evaluation.test_evaluation import scenarios

    me = psutil.Process()
    seen: list[dict[str, Any]] = []
    workers: list[int] = []

    def look(_: object) -> None:
        seen.extend(listeners(me))
        workers.append(sum(p.ppid() != me.pid for p in me.children(recursive=True)))  # forked by the forkserver

    evaluate(scenarios(), PlannerSpec("idm"), SimConfig(), workers=2, progress=False, on_result=look)
    print(json.dumps({"listeners": seen, "workers": workers}))


def with_bus() -> None:
    """Print the sockets of this process while a deploy Bus with a writer and a reader is open."""
    from diffplan.deploy import messages as m
    from diffplan.deploy.config import DeployConfig
    from diffplan.deploy.dds import Bus

    bus = Bus(DeployConfig(domain_id=100 + secrets.randbelow(120), namespace=f"t_{secrets.token_hex(4)}"))
    bus.outbox("ego_state", m.EgoStateMsg)
    bus.inbox("ego_state", m.EgoStateMsg, m.decode_ego_state)
    time.sleep(0.2)
    print(json.dumps({"listeners": listeners()}))


def test_the_listing_sees_wildcard_and_loopback_sockets_of_children() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import socket, sys, time\n"
                              "s = socket.socket(); s.bind(('0.0.0.0', 0)); s.listen()\n"
                              "print(s.getsockname()[1], flush=True); time.sleep(60)"],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        child_port = int(child.stdout.readline())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp, socket.socket() as tcp:
            udp.bind(("0.0.0.0", 0))
            tcp.bind(("127.0.0.1", 0))
            tcp.listen()
            found = {(s["pid"], s["proto"], s["addr"], s["port"]) for s in listeners()}
            assert (os.getpid(), "udp", "0.0.0.0", udp.getsockname()[1]) in found
            assert (os.getpid(), "tcp", "127.0.0.1", tcp.getsockname()[1]) in found
            assert (child.pid, "tcp", "0.0.0.0", child_port) in found
            assert {(s["addr"], s["port"]) for s in wide(listeners())} >= {("0.0.0.0", child_port),
                                                                           ("0.0.0.0", udp.getsockname()[1])}
    finally:
        child.kill()
        child.wait()


@pytest.mark.slow
def test_parallel_evaluation_opens_no_listener() -> None:
    got = _probe("from tests.test_listeners import during_evaluate; during_evaluate()")
    assert got["workers"] and got["workers"][0] == 2  # looked while both worker processes ran
    assert got["listeners"] == []


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "Cyclone DDS 11.0.1 binds its unicast and multicast receive sockets to INADDR_ANY whatever the "
    "configuration (src/core/ddsi/src/ddsi_udp.c, ddsi_udp_create_conn: bind_to_any for "
    "DDSI_TRAN_QOS_RECV_UC/RECV_MC); only the transmit socket is bound to 127.0.0.1. There is no "
    "option to change it: eclipse-cyclonedds/cyclonedds issues #1923 and #2090"))
def test_a_deploy_bus_listens_on_loopback_only() -> None:
    got = _probe("from tests.test_listeners import with_bus; with_bus()")
    assert got["listeners"], "the bus opened no socket at all"
    assert wide(got["listeners"]) == []
