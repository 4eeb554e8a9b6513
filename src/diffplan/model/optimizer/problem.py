"""The refinement problem: frozen dataclasses of batched torch tensors.

Everything is in the planning subject's frame at t = 0 (SPEC §3). Shapes use B scenes, T future
steps (80 in the planner), P reference-line points, N predicted agents.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from diffplan.errors import DataError

# nuPlan's Pacifica (SPEC §9): rear-axle-to-front 4.049 + to-rear 1.127, width 2.297, wheelbase 3.089.
EGO_LENGTH = 5.176
EGO_WIDTH = 2.297
EGO_WHEELBASE = 3.089

_WHERE = "RefinementProblem"


@dataclass(frozen=True)
class RefinementProblem:
    """One batch of trajectory-refinement problems.

    Attributes:
        init: (B, T, 4) initial trajectory (x, y, heading, speed) for t = 1..T.
        current: (B, 4) the fixed current state u_0 = (x_0, y_0, heading_0, speed_0).
        ref_xy: (B, P, 2) reference-line points (~1 m apart); valid points form a prefix.
        ref_heading: (B, P) heading of the segment leaving each point.
        ref_speed_limit: (B, P) speed limit (m/s) at each point.
        ref_mask: (B, P) bool, valid reference points. A scene with fewer than two valid,
            distinct points has no reference line: its efficiency and safety terms get zero weight.
        agent_xyh: (B, N, T, 3) predicted agent poses for t = 1..T (N may be 0).
        agent_size: (B, N, 2) agent (length, width).
        agent_mask: (B, N, T) bool, valid predicted poses.
        ego_length, ego_width: the planning subject's box (m), one value for the batch or a
            (B,) tensor per scene (augmented samples re-centre on subjects of other sizes).
        wheelbase: the subject's wheelbase (m).
    """

    init: Tensor
    current: Tensor
    ref_xy: Tensor
    ref_heading: Tensor
    ref_speed_limit: Tensor
    ref_mask: Tensor
    agent_xyh: Tensor
    agent_size: Tensor
    agent_mask: Tensor
    ego_length: float | Tensor = EGO_LENGTH
    ego_width: float | Tensor = EGO_WIDTH
    wheelbase: float = EGO_WHEELBASE

    @property
    def batch_size(self) -> int:
        return int(self.init.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.init.shape[1])

    @property
    def num_agents(self) -> int:
        return int(self.agent_xyh.shape[1])

    def with_init(self, init: Tensor) -> RefinementProblem:
        """The same problem started from another (B, T, 4) trajectory."""
        return dataclasses.replace(self, init=init)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> RefinementProblem:
        """Cast the floating tensors to ``dtype`` and move everything to ``device``."""
        changes: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                cast = dtype if value.is_floating_point() else None
                changes[f.name] = value.to(device=device, dtype=cast)
        return dataclasses.replace(self, **changes)

    def validate(self) -> None:
        """Raise :class:`DataError` naming the field if shapes, dtypes or values are inconsistent."""
        _check_shape("init", self.init, (None, None, 4))
        b, t = self.batch_size, self.horizon
        if t < 2:
            raise DataError(_WHERE, "init", tuple(self.init.shape), "horizon must have at least 2 steps")
        _check_shape("current", self.current, (b, 4))
        _check_shape("ref_xy", self.ref_xy, (b, None, 2))
        p = int(self.ref_xy.shape[1])
        _check_shape("ref_heading", self.ref_heading, (b, p))
        _check_shape("ref_speed_limit", self.ref_speed_limit, (b, p))
        _check_shape("ref_mask", self.ref_mask, (b, p))
        _check_shape("agent_xyh", self.agent_xyh, (b, None, t, 3))
        n = self.num_agents
        _check_shape("agent_size", self.agent_size, (b, n, 2))
        _check_shape("agent_mask", self.agent_mask, (b, n, t))
        for name in ("init", "current", "ref_xy", "ref_heading", "ref_speed_limit", "agent_xyh", "agent_size"):
            if not getattr(self, name).is_floating_point():
                raise DataError(_WHERE, name, getattr(self, name).dtype, "must be a floating tensor")
        for name in ("ref_mask", "agent_mask"):
            if getattr(self, name).dtype != torch.bool:
                raise DataError(_WHERE, name, getattr(self, name).dtype, "must be a bool tensor")
        self._validate_values()

    def _values_look_valid(self) -> bool:
        """One fused check of what :meth:`_validate_values` checks (it costs a few tensor operations
        instead of a few dozen); the detailed checks run only when it fails, to name the culprit."""
        mask, agent_mask = self.ref_mask, self.agent_mask
        prefix = not bool((mask[:, 1:] & ~mask[:, :-1]).any()) if mask.shape[1] else True
        # a sum is finite only if every summand is (inf - inf is NaN)
        ref_sum = torch.where(mask, self.ref_xy.sum(-1) + self.ref_heading + self.ref_speed_limit, 0.0)
        agent_sum = torch.where(agent_mask, self.agent_xyh.sum(-1), 0.0)
        # finite and positive sizes of the agents that appear: min > 0 fails on NaN too
        size = torch.where(agent_mask.any(-1)[..., None], self.agent_size, 1.0)
        positive = bool(size.amin() > 0) if size.numel() else True
        return prefix and positive and bool(torch.isfinite(ref_sum.sum() + agent_sum.sum() + size.sum()))

    def _validate_values(self) -> None:
        if self._values_look_valid():
            self._validate_sizes()
            return
        mask = self.ref_mask
        if p := mask.shape[1]:
            # valid points must be a prefix: once False, never True again
            later_true = mask[:, 1:] & ~mask[:, :-1]
            if bool(later_true.any()):
                scene = int(later_true.any(dim=1).nonzero()[0, 0])
                raise DataError(_WHERE, f"ref_mask[{scene}]", mask[scene].int().tolist()[:p],
                                "valid reference points must form a prefix")
        ref_vals = torch.cat([self.ref_xy, self.ref_heading[..., None], self.ref_speed_limit[..., None]], dim=-1)
        _check_finite("ref_xy/ref_heading/ref_speed_limit", ref_vals[mask])
        _check_finite("agent_xyh", self.agent_xyh[self.agent_mask])
        sizes = self.agent_size[self.agent_mask.any(dim=-1)]
        _check_finite("agent_size", sizes)
        if bool((sizes <= 0).any()):
            raise DataError(_WHERE, "agent_size", float(sizes.min()), "agent length and width must be positive")
        self._validate_sizes()

    def _validate_sizes(self) -> None:
        for name in ("ego_length", "ego_width", "wheelbase"):
            value = getattr(self, name)
            if isinstance(value, Tensor):
                _check_shape(name, value, (self.batch_size,))
                if not value.is_floating_point():
                    raise DataError(_WHERE, name, value.dtype, "must be a floating tensor")
                bad = ~(torch.isfinite(value) & (value > 0))
                if bool(bad.any()):
                    raise DataError(_WHERE, name, float(value[bad][0]), "must be finite and positive")
            elif not value > 0:
                raise DataError(_WHERE, name, value, "must be positive")


def _check_shape(name: str, tensor: Tensor, expected: tuple[int | None, ...]) -> None:
    shape = tuple(tensor.shape)
    ok = len(shape) == len(expected) and all(e is None or s == e for s, e in zip(shape, expected))
    if not ok:
        shown = tuple("*" if e is None else e for e in expected)
        raise DataError(_WHERE, name, shape, f"expected shape {shown}")


def _check_finite(name: str, values: Tensor) -> None:
    bad = ~torch.isfinite(values)
    if bool(bad.any()):
        raise DataError(_WHERE, name, float(values[bad][0]), "valid entries must be finite")
