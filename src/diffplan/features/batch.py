"""The planner's input: PLUTO-style vectorised features in the planning subject's frame.

``PlanningFeatures`` is one sample (numpy); ``collate`` stacks samples into a ``PlanningBatch``
(torch) with a leading batch dimension B. The frame is the subject's box centre at t = 0, x along
its heading (Eq. 1: p~ = R(-theta_c)(p - p_c)). Shapes (per sample) use the sizes of
``FeatureConfig``: A agents (20), H history steps incl. now (21), F future steps (80), L lanes,
P points per lane polyline, C crosswalks, Q points per crosswalk, R reference lines, S points per
reference line. Padding is zeros with the matching mask False.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from diffplan.errors import DataError

EGO_STATE = ("x", "y", "heading", "v", "a", "yaw_rate", "steering")  #: ego_state channels
AGENT_STATE = ("x", "y", "heading", "vx", "vy", "length", "width")  #: agent_history channels


#: (low, high) of each FeatureConfig field: sizes are in [low, high], distances (m) in (low, high]; far
#: beyond PLUTO's sizes (20 agents, 48 lanes, 120 reference points) yet small enough that one sample stays
#: a few MB
FEATURE_BOUNDS: dict[str, tuple[float, float]] = {
    "num_agents": (1, 512), "history_steps": (1, 200), "future_steps": (1, 400), "query_radius": (0.0, 1000.0),
    "num_lanes": (1, 1024), "lane_points": (2, 200), "num_crosswalks": (1, 256), "crosswalk_points": (3, 200),
    "num_ref_lines": (1, 64), "ref_points": (2, 2000), "ref_spacing": (0.0, 10.0),
}
_FLOAT_FIELDS = ("query_radius", "ref_spacing")


@dataclass(frozen=True)
class FeatureConfig:
    num_agents: int = 20  # N_A
    history_steps: int = 21  # T_H + 1 (2 s at 0.1 s, now included)
    future_steps: int = 80  # T_F
    query_radius: float = 60.0  # agents and map elements within this distance of the subject
    num_lanes: int = 48
    lane_points: int = 20
    num_crosswalks: int = 6
    crosswalk_points: int = 16
    num_ref_lines: int = 6
    ref_points: int = 120  # S
    ref_spacing: float = 1.0  # metres between reference-line points (S * spacing = 120 m)

    def __post_init__(self) -> None:
        """Every size is an int and every distance a finite float within ``FEATURE_BOUNDS``: a config
        read from a checkpoint or a cache manifest sizes arrays and the planner's view, so a corrupted one
        (num_agents=10^7, query_radius=NaN) must fail here, not allocate gigabytes or plan blind."""
        for name, (lo, hi) in FEATURE_BOUNDS.items():
            value = getattr(self, name)
            is_int = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
            if name in _FLOAT_FIELDS:
                ok = (is_int or isinstance(value, float | np.floating)) and math.isfinite(value) and lo < value <= hi
                what = f"a finite number in ({lo:g}, {hi:g}]"
            else:
                ok = is_int and lo <= value <= hi
                what = f"an integer in [{lo}, {hi}]"
            if not ok:
                raise DataError("FeatureConfig", name, value, f"must be {what}")


@dataclass(frozen=True, eq=False)
class PlanningFeatures:
    """One planning sample. Float arrays are float32, masks bool, categories int64.

    ego_state (7,) EGO_STATE now (x = y = heading = 0 by construction); ego_size (2,) length, width;
    ego_history (H, 7) AGENT_STATE of the subject over the history; ego_history_valid (H,);
    agent_history (A, H, 7) AGENT_STATE; agent_valid (A, H); agent_type (A,) AgentType;
    agent_future (A, F, 3) x, y, heading; agent_future_valid (A, F);
    lane_points (L, 3, P, 2) centre, left, right polylines; lane_valid (L,); lane_kind (L,) LaneKind;
    lane_on_route (L,) bool; lane_light (L,) LightState; lane_speed_limit (L,) m/s (0 when unknown);
    lane_has_speed_limit (L,) bool; crosswalk_points (C, Q, 2); crosswalk_valid (C,);
    ref_points (R, S, 2); ref_heading (R, S); ref_speed_limit (R, S) m/s; ref_point_valid (R, S);
    ref_valid (R,); ego_future (F, 4) x, y, heading, v; ego_future_valid (F,);
    labels for the LLM alignment heads: light_ahead () LightState of the lane the subject enters next,
    adjacent_lanes (2,) left / right lane exists, lane_change_soon () within the next 5 s.
    """

    ego_state: NDArray[np.float32]
    ego_size: NDArray[np.float32]
    ego_history: NDArray[np.float32]
    ego_history_valid: NDArray[np.bool_]
    agent_history: NDArray[np.float32]
    agent_valid: NDArray[np.bool_]
    agent_type: NDArray[np.int64]
    agent_future: NDArray[np.float32]
    agent_future_valid: NDArray[np.bool_]
    lane_points: NDArray[np.float32]
    lane_valid: NDArray[np.bool_]
    lane_kind: NDArray[np.int64]
    lane_on_route: NDArray[np.bool_]
    lane_light: NDArray[np.int64]
    lane_speed_limit: NDArray[np.float32]
    lane_has_speed_limit: NDArray[np.bool_]
    crosswalk_points: NDArray[np.float32]
    crosswalk_valid: NDArray[np.bool_]
    ref_points: NDArray[np.float32]
    ref_heading: NDArray[np.float32]
    ref_speed_limit: NDArray[np.float32]
    ref_point_valid: NDArray[np.bool_]
    ref_valid: NDArray[np.bool_]
    ego_future: NDArray[np.float32]
    ego_future_valid: NDArray[np.bool_]
    light_ahead: NDArray[np.int64]
    adjacent_lanes: NDArray[np.bool_]
    lane_change_soon: NDArray[np.bool_]

    def arrays(self) -> dict[str, NDArray[Any]]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def validate(self, cfg: FeatureConfig = FeatureConfig()) -> PlanningFeatures:
        """Check every shape and dtype against the config; raises ValueError naming the field."""
        a, h, f, l, p = cfg.num_agents, cfg.history_steps, cfg.future_steps, cfg.num_lanes, cfg.lane_points
        c, q, r, s = cfg.num_crosswalks, cfg.crosswalk_points, cfg.num_ref_lines, cfg.ref_points
        expected = {
            "ego_state": (7,), "ego_size": (2,), "ego_history": (h, 7), "ego_history_valid": (h,),
            "agent_history": (a, h, 7), "agent_valid": (a, h), "agent_type": (a,), "agent_future": (a, f, 3),
            "agent_future_valid": (a, f), "lane_points": (l, 3, p, 2), "lane_valid": (l,), "lane_kind": (l,),
            "lane_on_route": (l,), "lane_light": (l,), "lane_speed_limit": (l,), "lane_has_speed_limit": (l,),
            "crosswalk_points": (c, q, 2), "crosswalk_valid": (c,), "ref_points": (r, s, 2), "ref_heading": (r, s),
            "ref_speed_limit": (r, s), "ref_point_valid": (r, s), "ref_valid": (r,), "ego_future": (f, 4),
            "ego_future_valid": (f,), "light_ahead": (), "adjacent_lanes": (2,), "lane_change_soon": (),
        }
        for name, shape in expected.items():
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"PlanningFeatures.{name} shape {arr.shape} != {shape}")
            kind = {"f": np.float32, "b": np.bool_, "i": np.int64}[arr.dtype.kind]
            if arr.dtype != kind:
                raise ValueError(f"PlanningFeatures.{name} dtype {arr.dtype}")
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                raise ValueError(f"PlanningFeatures.{name} has non-finite values")
        return self


@dataclass(frozen=True, eq=False)
class PlanningBatch:
    """``PlanningFeatures`` stacked along a leading batch dimension B, as torch tensors; the same
    field names and meanings (e.g. agent_history (B, A, H, 7))."""

    ego_state: torch.Tensor
    ego_size: torch.Tensor
    ego_history: torch.Tensor
    ego_history_valid: torch.Tensor
    agent_history: torch.Tensor
    agent_valid: torch.Tensor
    agent_type: torch.Tensor
    agent_future: torch.Tensor
    agent_future_valid: torch.Tensor
    lane_points: torch.Tensor
    lane_valid: torch.Tensor
    lane_kind: torch.Tensor
    lane_on_route: torch.Tensor
    lane_light: torch.Tensor
    lane_speed_limit: torch.Tensor
    lane_has_speed_limit: torch.Tensor
    crosswalk_points: torch.Tensor
    crosswalk_valid: torch.Tensor
    ref_points: torch.Tensor
    ref_heading: torch.Tensor
    ref_speed_limit: torch.Tensor
    ref_point_valid: torch.Tensor
    ref_valid: torch.Tensor
    ego_future: torch.Tensor
    ego_future_valid: torch.Tensor
    light_ahead: torch.Tensor
    adjacent_lanes: torch.Tensor
    lane_change_soon: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.ego_state.shape[0])

    def to(self, device: torch.device | str) -> PlanningBatch:
        return PlanningBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def select(self, idx: torch.Tensor | slice) -> PlanningBatch:
        return PlanningBatch(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


def collate(samples: list[PlanningFeatures]) -> PlanningBatch:
    """Stack samples into a batch (the PyTorch DataLoader ``collate_fn``)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    return PlanningBatch(**{f.name: torch.from_numpy(np.stack([getattr(s, f.name) for s in samples]))
                            for f in fields(PlanningFeatures)})
