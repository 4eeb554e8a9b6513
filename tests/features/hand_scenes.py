"""Hand-made tracks and maps with known geometry for the feature and augmentation tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from diffplan.scenario.datatypes import (
    AgentTracks,
    AgentType,
    Lane,
    LaneMap,
    Metadata,
    Scenario,
    TrafficLights,
)
from diffplan.scenario.io import save_scenario
from tests.scenes import straight_lanes

T = 171
DT = 0.1


def path_track(x: NDArray[np.float64], y: NDArray[np.float64], heading: NDArray[np.float64] | None = None,
               length: float = 4.5, width: float = 2.0) -> dict[str, NDArray[np.float64]]:
    """Columns of one track from its centre path; velocity by central differences, heading along it."""
    vx, vy = np.gradient(x, DT), np.gradient(y, DT)
    h = np.unwrap(np.arctan2(vy, vx)) if heading is None else heading
    n = len(x)
    return {"x": x, "y": y, "heading": h, "vx": vx, "vy": vy, "length": np.full(n, length),
            "width": np.full(n, width)}


def tracks(rows: list[dict[str, NDArray[np.float64]]], valid: list[NDArray[np.bool_]] | None = None,
           types: list[AgentType] | None = None, ids: list[str] | None = None) -> AgentTracks:
    n = len(rows)
    cols = {k: np.stack([r[k] for r in rows]) for k in ("x", "y", "heading", "vx", "vy", "length", "width")}
    return AgentTracks(ids=np.array(ids or [f"a{i}" for i in range(n)]),
                       types=np.array([int(t) for t in (types or [AgentType.VEHICLE] * n)], np.int8),
                       valid=np.stack(valid) if valid is not None else np.ones((n, len(rows[0]["x"])), bool), **cols)


def straight(x0: float, y0: float, speed: float, steps: int = T,
             heading: float = 0.0) -> dict[str, NDArray[np.float64]]:
    t = np.arange(steps) * DT
    return path_track(x0 + speed * np.cos(heading) * t, y0 + speed * np.sin(heading) * t)


def circle(cx: float, cy: float, radius: float, speed: float, steps: int = T, phase: float = -np.pi / 2
           ) -> dict[str, NDArray[np.float64]]:
    """Counter-clockwise circle at constant speed: |a_lat| = speed^2 / radius."""
    ang = phase + speed / radius * np.arange(steps) * DT
    return path_track(cx + radius * np.cos(ang), cy + radius * np.sin(ang))


def log_of(tr: AgentTracks, lane_map: LaneMap | None = None, ego_id: str | None = None, recording: str = "rec",
           source: str = "synthetic", lights: TrafficLights | None = None) -> Scenario:
    return Scenario(id=recording, timestamps=np.arange(tr.num_steps) * DT, tracks=tr,
                    map=lane_map if lane_map is not None else straight_lanes(),
                    metadata=Metadata(source=source, recording=recording), traffic_lights=lights or TrafficLights(),
                    ego_id=ego_id).validate()


def junction_map() -> LaneMap:
    """West-east road through a junction: A (x 0..100), J (x 100..130, intersection), B (x 130..300)."""
    def lane(lid: str, x0: float, x1: float, **kw: object) -> Lane:
        x = np.linspace(x0, x1, 11)
        return Lane(id=lid, centerline=np.stack([x, np.zeros_like(x)], -1),
                    left_boundary=np.stack([x, np.full_like(x, 1.75)], -1),
                    right_boundary=np.stack([x, np.full_like(x, -1.75)], -1), speed_limit=13.9, **kw)  # type: ignore[arg-type]

    return LaneMap(lanes={"A": lane("A", 0, 100, successors=("J",)),
                          "J": lane("J", 100, 130, successors=("B",), predecessors=("A",), is_intersection=True),
                          "B": lane("B", 130, 300, predecessors=("J",))})


def write_sumo_recording(scn: Scenario, root: Path, name: str) -> Path:
    """A hand-made log written as a ``sumo`` recording (the native archive the sumo loader reads)."""
    from dataclasses import replace

    folder = root / name
    folder.mkdir(parents=True, exist_ok=True)
    meta = replace(scn.metadata, source="sumo", recording=name)
    save_scenario(replace(scn, id=name, metadata=meta), folder / "sumo_log.npz")
    return folder
