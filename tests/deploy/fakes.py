"""Stand-ins for one side of the link, so that a test controls every message the other side gets."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from diffplan.deploy import messages as m
from diffplan.deploy.config import DeployConfig, ScenarioRef
from diffplan.deploy.dds import LATCHED_QOS, Bus
from diffplan.planning.interface import PlannerInput
from diffplan.planning.log_replay import LogReplayPlanner
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import SimConfig, SimWorld, history_input


def wait_for(pred: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(step_s)
    return True


def start_node(module: str, args: list[str], cfg: DeployConfig, folder: Path,
               processes: list[subprocess.Popen[bytes]]) -> tuple[subprocess.Popen[bytes], Path]:
    """``python -m module`` with the config in ``folder``; returns the process and its log file."""
    folder.mkdir(parents=True, exist_ok=True)
    config = folder / "deploy.json"
    config.write_text(cfg.to_json())
    log = folder / f"{module.rsplit('.', 1)[-1]}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", module, "--config", str(config), *args],
                                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    processes.append(proc)
    return proc, log


def log_replay_inputs(scenario: Scenario, steps: int) -> list[PlannerInput]:
    """The planner inputs of ``steps`` iterations of a reactive run that follows the log."""
    world = SimWorld(scenario, SimConfig(mode="reactive"))
    planner = LogReplayPlanner(scenario)
    states = [world.initial_state()]
    observations = [world.observe(states[0])]
    out = []
    for _ in range(steps):
        inp = history_input(world, states, observations)
        out.append(inp)
        states.append(world.step(states[-1], planner.compute_trajectory(inp)))
        observations.append(world.observe(states[-1]))
    return out


class FakeWorld:
    """Publishes route and world state as the world node does; collects the planner's trajectories."""

    def __init__(self, cfg: DeployConfig) -> None:
        self.bus = Bus(cfg)
        self.route_out = self.bus.outbox("route", m.RouteMsg, LATCHED_QOS)
        self.ego_out = self.bus.outbox("ego_state", m.EgoStateMsg)
        self.objects_out = self.bus.outbox("objects", m.ObjectsMsg)
        self.lights_out = self.bus.outbox("traffic_lights", m.TrafficLightsMsg)
        self.plans = self.bus.inbox("trajectory", m.TrajectoryMsg, m.decode_trajectory, admit=False)
        self.received: list[tuple[float, m.PlannedTrajectory]] = []

    def route(self, ref: ScenarioRef, episode: int = 0, status: m.RouteStatus = m.RouteStatus.RUNNING) -> None:
        self.route_out.write(m.encode_route(self.route_out.next_meta(), episode, status, ref, ("L0_0",),
                                            np.zeros(3), SimConfig().vehicle))

    def state(self, inp: PlannerInput, episode: int = 0, iteration: int | None = None,
              stamp_ns: int | None = None) -> list[Any]:
        """Encode (and send) the three messages of one iteration; returns them for re-sending."""
        k = inp.iteration if iteration is None else iteration
        now = time.time_ns() if stamp_ns is None else stamp_ns
        msgs = [m.encode_ego_state(self.ego_out.next_meta(now), episode, "road", k, inp.time_s, inp.ego_history),
                m.encode_objects(self.objects_out.next_meta(now), episode, "road", k, inp.agents),
                m.encode_traffic_lights(self.lights_out.next_meta(now), episode, "road", k, inp.traffic_lights)]
        self.send(msgs)
        return msgs

    def send(self, msgs: list[Any]) -> None:
        for out, msg in zip((self.ego_out, self.objects_out, self.lights_out), msgs):
            out.write(msg)

    def collect(self) -> list[m.PlannedTrajectory]:
        for p in self.plans.poll():
            self.received.append((time.monotonic(), p))
        return [p for _, p in self.received]

    def connected(self) -> bool:
        return all(o.matched() for o in (self.route_out, self.ego_out, self.objects_out, self.lights_out))
