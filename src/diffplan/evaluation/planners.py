"""Planners by name, built per scenario from a small frozen spec (so worker processes can build them)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from diffplan.errors import DiffplanError
from diffplan.planning.interface import Planner
from diffplan.scenario.datatypes import Scenario


@dataclass(frozen=True)
class PlannerSpec:
    """``name`` from PLANNERS; ``checkpoint`` for learned planners; ``options`` free key=value pairs."""

    name: str
    checkpoint: str | None = None
    options: tuple[tuple[str, str], ...] = ()

    def option(self, key: str, default: str | None = None) -> str | None:
        return dict(self.options).get(key, default)


def _log_replay(spec: PlannerSpec, scenario: Scenario) -> Planner:
    from diffplan.planning.log_replay import LogReplayPlanner

    return LogReplayPlanner(scenario)


def _idm(spec: PlannerSpec, scenario: Scenario) -> Planner:
    from diffplan.planning.idm_planner import IDMPlanner

    return IDMPlanner()


def _pdm_closed(spec: PlannerSpec, scenario: Scenario) -> Planner:
    module = importlib.import_module("diffplan.planning.pdm")
    planner: Planner = module.PDMClosedPlanner()
    return planner


def _learned(spec: PlannerSpec, scenario: Scenario) -> Planner:
    if not spec.checkpoint:
        raise DiffplanError("--planner learned needs --checkpoint RUN_DIR (or a checkpoint file)")
    module = importlib.import_module("diffplan.planning.learned")
    planner: Planner = module.LearnedPlanner.from_checkpoint(spec.checkpoint, **dict(spec.options))
    return planner


def _remote(spec: PlannerSpec, scenario: Scenario) -> Planner:
    module = importlib.import_module("diffplan.deploy.remote")
    planner: Planner = module.RemotePlanner.from_options(dict(spec.options))
    return planner


PLANNERS: dict[str, Callable[[PlannerSpec, Scenario], Planner]] = {
    "log-replay": _log_replay,
    "idm": _idm,
    "pdm-closed": _pdm_closed,
    "learned": _learned,
    "remote": _remote,
}


def build_planner(spec: PlannerSpec, scenario: Scenario) -> Planner:
    if spec.name not in PLANNERS:
        raise DiffplanError(f"unknown planner {spec.name!r}; known: {', '.join(PLANNERS)}")
    return PLANNERS[spec.name](spec, scenario)


def parse_options(pairs: list[str]) -> tuple[tuple[str, str], ...]:
    """``--option KEY=VALUE`` arguments as PlannerSpec options."""
    out = []
    for p in pairs:
        if "=" not in p:
            raise DiffplanError(f"--option expects KEY=VALUE, got {p!r}")
        k, v = p.split("=", 1)
        out.append((k, v))
    return tuple(out)
