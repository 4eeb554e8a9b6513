"""Cost weights: a small network gives relative weights, fixed factors emphasise categories.

Weight of group g = softplus(net(context))_g * factor[category(g)] * switch[category(g)].
Softplus (not softmax x G) keeps every group's weight independent and positive; the output
layer starts at zero weight and a bias of log(e - 1), so every relative weight starts at 1.
Without a context the network gets a constant input of 1 (DIPP's cost MLP), i.e. the weights
are learnt but not scene-dependent. Category switches turn efficiency, comfort or safety off
(the R1/R2/R3 ablations); kinematics is always on.

``normalize`` divides the relative weights by their mean over the enabled groups (DIPP's softmax
plays this role). Training with L_cost needs it: LM's step is invariant to a common scale of all
weights (up to the tiny damping epsilon), so L_plan gives that scale no gradient while L_cost,
the weighted cost itself, would shrink it towards zero and with it the refinement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from diffplan.model.optimizer.residuals import GROUP_CATEGORIES, GROUP_NAMES

CATEGORIES: tuple[str, ...] = ("efficiency", "comfort", "safety", "kinematics")


@dataclass(frozen=True)
class CategorySwitches:
    """Which residual categories take part (kinematics always does)."""

    efficiency: bool = True
    comfort: bool = True
    safety: bool = True

    def enabled(self, category: str) -> bool:
        return category == "kinematics" or bool(getattr(self, category))

    def group_mask(self) -> tuple[bool, ...]:
        """Per residual group (``GROUP_NAMES`` order): is it on."""
        return tuple(self.enabled(c) for c in GROUP_CATEGORIES)


@dataclass(frozen=True)
class CategoryFactors:
    """Fixed multipliers per category (safety emphasised)."""

    efficiency: float = 1.0
    comfort: float = 1.0
    safety: float = 10.0
    kinematics: float = 1.0

    def per_group(self) -> tuple[float, ...]:
        return tuple(float(getattr(self, c)) for c in GROUP_CATEGORIES)


@dataclass(frozen=True)
class CostWeights:
    """Weights of the residual groups.

    Attributes:
        values: (B, G) or (1, G) non-negative weights in ``GROUP_NAMES`` order.
        enabled: which groups the optimizer evaluates at all (length G).
    """

    values: Tensor
    enabled: tuple[bool, ...]

    def __post_init__(self) -> None:
        if self.values.ndim != 2 or self.values.shape[1] != len(GROUP_NAMES):
            raise ValueError(f"values must be (B, {len(GROUP_NAMES)}), got {tuple(self.values.shape)}")
        if len(self.enabled) != len(GROUP_NAMES):
            raise ValueError(f"enabled must have {len(GROUP_NAMES)} entries")
        for on, cat, name in zip(self.enabled, GROUP_CATEGORIES, GROUP_NAMES):
            if cat == "kinematics" and not on:
                raise ValueError(f"kinematics group {name!r} cannot be switched off")

    @staticmethod
    def constant(values: Tensor | list[float], switches: CategorySwitches | None = None) -> CostWeights:
        """Weights from a (G,) or (B, G) tensor or list, with optional category switches."""
        switches = switches or CategorySwitches()
        vals = torch.as_tensor(values)
        vals = vals[None] if vals.ndim == 1 else vals
        mask = torch.tensor(switches.group_mask(), dtype=vals.dtype, device=vals.device)
        return CostWeights(values=vals * mask, enabled=switches.group_mask())

    def active(self, batch: int) -> Tensor:
        """(B, G_active) weights of the enabled groups."""
        idx = [g for g, on in enumerate(self.enabled) if on]
        return self.values[:, idx].expand(batch, len(idx))


class CostWeightNet(nn.Module):
    """MLP(context) -> softplus relative weights x fixed category factors x switches."""

    def __init__(self, context_dim: int = 0, hidden: int = 64, switches: CategorySwitches | None = None,
                 factors: CategoryFactors | None = None, normalize: bool = False) -> None:
        super().__init__()
        self.context_dim = context_dim
        self.normalize = normalize
        self.switches = switches or CategorySwitches()
        self.factors = factors or CategoryFactors()
        groups = len(GROUP_NAMES)
        self.mlp = nn.Sequential(nn.Linear(max(context_dim, 1), hidden), nn.ReLU(), nn.Linear(hidden, groups))
        out = self.mlp[-1]
        assert isinstance(out, nn.Linear)
        nn.init.zeros_(out.weight)
        nn.init.constant_(out.bias, math.log(math.e - 1.0))
        enabled = torch.tensor(self.switches.group_mask(), dtype=torch.float32)
        self.register_buffer("scale", torch.tensor(self.factors.per_group()) * enabled, persistent=False)
        self.register_buffer("enabled", enabled, persistent=False)

    def forward(self, context: Tensor | None = None) -> CostWeights:
        """``context`` (B, context_dim), or None for the constant input -> weights (B or 1, G)."""
        if context is None:
            if self.context_dim:
                raise ValueError(f"this network needs a (B, {self.context_dim}) context")
            first = self.mlp[0]
            assert isinstance(first, nn.Linear)
            context = torch.ones(1, 1, dtype=first.weight.dtype, device=first.weight.device)
        elif context.ndim != 2 or context.shape[1] != self.context_dim:
            raise ValueError(f"context must be (B, {self.context_dim}), got {tuple(context.shape)}")
        relative = nn.functional.softplus(self.mlp(context))
        if self.normalize:
            enabled = self.get_buffer("enabled").to(relative.dtype)
            relative = relative * (enabled.sum() / (relative * enabled).sum(-1, keepdim=True))
        scale = self.get_buffer("scale").to(relative.dtype)
        return CostWeights(values=relative * scale, enabled=self.switches.group_mask())
