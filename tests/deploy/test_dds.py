"""The middleware in one process: loopback-only config, validated inboxes, latched routes, size cap."""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cyclonedds._clayer import ddspy_write  # fault injection: write raw CDR bytes as a broken peer would

from diffplan.deploy import messages as m
from diffplan.deploy.config import DeployConfig, ScenarioRef
from diffplan.deploy.dds import LATCHED_QOS, Bus, loopback_config
from diffplan.sim.datatypes import VehicleParameters
from tests.deploy.test_messages import planner_input


def poll_until(inbox: Any, n: int, timeout_s: float = 5.0) -> list[Any]:
    got: list[Any] = []
    end = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < end:
        time.sleep(0.02)
        got += inbox.poll()
    return got


def test_config_is_loopback_only_and_leaves_no_file(deploy_cfg: DeployConfig) -> None:
    xml = loopback_config(deploy_cfg)
    assert '<NetworkInterface name="lo"/>' in xml
    assert "<AllowMulticast>false</AllowMulticast>" in xml
    assert '<Peer address="127.0.0.1"/>' in xml
    assert "eth0" not in xml
    before = set(Path(tempfile.gettempdir()).glob("diffplan-dds-*"))
    Bus(deploy_cfg)
    assert set(Path(tempfile.gettempdir()).glob("diffplan-dds-*")) == before


def test_inbox_accepts_once_and_logs_corrupt_payloads(deploy_cfg: DeployConfig,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    bus = Bus(deploy_cfg)
    out = bus.outbox("ego_state", m.EgoStateMsg)
    inbox = bus.inbox("ego_state", m.EgoStateMsg, m.decode_ego_state, max_age_s=5.0)
    assert out.wait_matched(5.0)
    inp = planner_input()
    msg = m.encode_ego_state(out.next_meta(), 0, "road", 0, 0.0, inp.ego_history)
    out.write(msg)
    out.write(msg)  # duplicated on the way
    raw = bytearray(m.encode_ego_state(out.next_meta(), 0, "road", 1, 0.1, inp.ego_history).serialize())
    n = raw.find((len(inp.ego_history.x)).to_bytes(4, "little"))  # the length of the first float sequence
    raw[n:n + 4] = (len(inp.ego_history.x) + 1).to_bytes(4, "little")  # still decodes, but the fields shift
    with caplog.at_level(logging.WARNING, logger="diffplan.deploy"):
        assert ddspy_write(out._writer._ref, bytes(raw)) == 0
        assert ddspy_write(out._writer._ref, b"\x00\x01\x00\x00garbage") < 0  # Cyclone refuses broken CDR itself
        good = m.encode_ego_state(out.next_meta(), 0, "road", 2, 0.2, inp.ego_history)
        out.write(good)
        got = poll_until(inbox, 2)
    assert [f.iteration for f in got] == [0, 2]
    assert inbox.rejected == {"duplicate": 1, "invalid": 1}
    assert any("rejected invalid" in r.getMessage() and "ego_state" in r.getMessage() for r in caplog.records)


def test_late_joiner_gets_the_latched_route(deploy_cfg: DeployConfig) -> None:
    bus = Bus(deploy_cfg)
    out = bus.outbox("route", m.RouteMsg, LATCHED_QOS)
    ref = ScenarioRef("road", ("/x.npz",))
    out.write(m.encode_route(out.next_meta(), 4, m.RouteStatus.RUNNING, ref, ("L0_0",), np.zeros(3),
                             VehicleParameters()))
    late = Bus(deploy_cfg)  # a node (re)started after the route was sent
    inbox = late.inbox("route", m.RouteMsg, m.decode_route, qos=LATCHED_QOS)
    got = poll_until(inbox, 1)
    assert [(r.episode, r.ref) for r in got] == [(4, ref)]


def test_cyclone_drops_samples_above_the_size_cap(deploy_cfg: DeployConfig) -> None:
    cfg = replace(deploy_cfg, domain_id=231, max_message_bytes=2**16)  # the other tests use domains 100-219
    bus = Bus(cfg)
    out = bus.outbox("ego_state", m.EgoStateMsg)
    inbox = bus.inbox("ego_state", m.EgoStateMsg, m.decode_ego_state, max_age_s=5.0)
    assert out.wait_matched(5.0)
    inp = planner_input()
    huge = replace(inp.ego_history, **{f: np.zeros(5000) for f in ("x", "y", "heading", "vx", "vy", "ax", "ay",
                                                                     "yaw_rate", "steering_angle")})
    assert not out.write(m.encode_ego_state(out.next_meta(), 0, "road", 0, 0.0, huge))  # 9 x 5000 doubles: 360 kB
    assert out.failed_writes == 1
    out.write(m.encode_ego_state(out.next_meta(), 0, "road", 1, 0.1, inp.ego_history))
    got = poll_until(inbox, 1)
    time.sleep(0.2)
    got += inbox.poll()
    assert [f.iteration for f in got] == [1]
