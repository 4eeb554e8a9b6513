"""UrbanDriver's policy network (l5kit planning/vectorized: open_loop_model.py, local_graph.py,
global_graph.py) on a ``PolylineScene``.

    every polyline's points (x, y, θ) / std ── Linear(3, D) + sinusoid(point index)
        ──▶ 3 PointNet subgraph layers, max-pool ──▶ one token per polyline, L2-normalised to √D
    ego token ──▶ attention (query: ego; keys: tokens + type embedding; values: tokens)
        ──▶ MLP (D → r·D → r·D → T·3) ──▶ x, y (× the per-step target scale), θ

Shapes: B batch, N = 1 + A + L + C polylines, P points per polyline, D model width, T future steps.
l5kit pads every polyline to the longest kind's points; each kind here goes through the subgraph
at its own length, which gives the same tokens (the padding is masked out of every max-pool, and
everything else acts per point) at a fraction of the cost for the 4-point agents.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffplan.features.batch import PlanningBatch
from diffplan.model.config import PlannerModelConfig
from diffplan.model.urbandriver.frames import AGENT_POINTS, EGO_POINTS, PolylineScene
from diffplan.scenario.datatypes import AgentType, LightState

#: the inputs' standardisation (open_loop_model.py): the ego's polyline by agent_std, every other
#: polyline (agents and map) by other_agent_std; channels x, y, θ (the map's θ channel is zero)
EGO_STD = (1.6919, 0.0365, 0.0218)
OTHER_STD = (33.2631, 21.3976, 1.5490)
#: per-step target scales of x and y: cubic polynomials in the step index (common.py
#: build_target_normalization; the y one is l5kit's, "manually decreased by 5")
SCALE_X = (3.28e-05, -0.0017684, 1.8088969, 2.211737)
SCALE_Y = (-5.67e-05, 0.0052056, 0.0138343, 0.0588579)
YAW_LIMIT = 0.3  #: rad per step: a heading change is 0.3 · tanh(raw) (closed_loop_model.py limit_predicted_yaw)

# polyline types of the global head's keys (global_graph.py VectorizedEmbedding, without its lane-boundary types)
EGO, AGENT_OTHER, AGENT_CAR, AGENT_BIKE, AGENT_PEDESTRIAN = 0, 1, 2, 3, 4
LANE_OF_LIGHT = {LightState.UNKNOWN: 5, LightState.RED: 6, LightState.YELLOW: 7, LightState.GREEN: 8}
CROSSWALK = 9
NUM_TYPES = 10
AGENT_OF_TYPE = {AgentType.VEHICLE: AGENT_CAR, AgentType.CYCLIST: AGENT_BIKE, AgentType.PEDESTRIAN: AGENT_PEDESTRIAN,
                 AgentType.STATIC: AGENT_OTHER}


def target_scale(steps: int) -> Tensor:
    """(T, 2) metres per unit of the head's x and y outputs at steps 1..T (also the loss's normaliser)."""
    t = np.arange(steps)
    return torch.from_numpy(np.stack([np.polyval(SCALE_X, t), np.polyval(SCALE_Y, t)], -1).astype(np.float32))


def sinusoid(points: int, dim: int) -> Tensor:
    """(P, D) position code of a point's index in its polyline (local_graph.py SinusoidalPositionalEmbedding):
    sin at the even channels, cos at the odd ones, frequencies 10⁴^(-2i/D)."""
    t = torch.arange(points, dtype=torch.float32).unsqueeze(1)
    omega = torch.exp(-math.log(1e4) / dim * torch.arange(0, dim, 2, dtype=torch.float32))
    pe = torch.zeros(points, dim)
    pe[:, 0::2] = torch.sin(t * omega)
    pe[:, 1::2] = torch.cos(t * omega)[:, : dim // 2]
    return pe


class SubgraphLayer(nn.Module):
    """A PointNet layer on (N, P, D): ReLU(LayerNorm(Linear, no bias)), each point concatenated with the
    max over the real points, Linear(2D, D) (local_graph.py LocalSubGraphLayer)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, dim, bias=False)
        self.norm = nn.LayerNorm(dim)
        self.remap = nn.Linear(2 * dim, dim)

    def forward(self, x: Tensor, invalid: Tensor) -> Tensor:
        h = F.relu(self.norm(self.linear(x)))
        pooled = h.masked_fill(invalid.unsqueeze(-1), float("-inf")).amax(dim=1, keepdim=True)
        return self.remap(torch.cat([h, pooled.expand_as(h)], dim=-1))


class LocalSubgraph(nn.Module):
    """(B, N, P, D) points with mask (B, N, P) -> (B, N, D): the layers and a final max-pool over the real
    points; polylines without a real point are left out and encode to zeros (local_graph.py LocalSubGraph)."""

    def __init__(self, layers: int, dim: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(SubgraphLayer(dim) for _ in range(layers))

    def forward(self, x: Tensor, valid: Tensor) -> Tensor:
        b, n, p, d = x.shape
        flat, ok = x.reshape(b * n, p, d), valid.reshape(b * n, p)
        real = ok.any(-1)
        h, invalid = flat[real], ~ok[real]
        for layer in self.layers:
            h = layer(h, invalid)
        pooled = h.masked_fill(invalid.unsqueeze(-1), float("-inf")).amax(dim=1)
        out = flat.new_zeros(b * n, d).index_put((real.nonzero().squeeze(-1),), pooled)
        return out.reshape(b, n, d)


def _table(codes: Mapping[Any, int], default: int) -> Tensor:
    """A lookup table indexed by an enum's value: ``codes[value]``, ``default`` where it names none."""
    lut = torch.full((max(int(k) for k in codes) + 1,), default, dtype=torch.long)
    for key, code in codes.items():
        lut[int(key)] = code
    return lut


#: polyline type by agent class and by lane light, built once (``polyline_types`` runs every call)
_AGENT_TYPES = _table(AGENT_OF_TYPE, AGENT_OTHER)
_LANE_TYPES = _table(LANE_OF_LIGHT, LANE_OF_LIGHT[LightState.UNKNOWN])


def _lookup(codes: Tensor, lut: Tensor, default: int) -> Tensor:
    """``lut[code]`` for every element of ``codes``, ``default`` for a code outside the table."""
    lut = lut.to(codes.device)
    known = (codes >= 0) & (codes < len(lut))
    return torch.where(known, lut[codes.clamp(0, len(lut) - 1)], default)


def polyline_types(batch: PlanningBatch) -> Tensor:
    """(B, N) the type index of every polyline: the ego, the agents by class, the lanes by their light,
    the crosswalks. Frame-independent, so one per batch serves every call of an unroll."""
    b, dev = batch.batch_size, batch.agent_type.device
    agents = _lookup(batch.agent_type.long(), _AGENT_TYPES, AGENT_OTHER)
    lanes = _lookup(batch.lane_light.long(), _LANE_TYPES, LANE_OF_LIGHT[LightState.UNKNOWN])
    walks = torch.full(batch.crosswalk_valid.shape, CROSSWALK, dtype=torch.long, device=dev)
    return torch.cat([torch.full((b, 1), EGO, dtype=torch.long, device=dev), agents, lanes, walks], dim=1)


class UrbanDriverNet(nn.Module):
    """``embed`` a ``PolylineScene`` into polyline tokens, ``plan`` from them: (B, T, 3) x, y, θ in the
    scene's frame (θ the running sum of per-step changes, each at most ``YAW_LIMIT``)."""

    scale: Tensor
    ego_std: Tensor
    other_std: Tensor
    pos: Tensor

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        d, f = cfg.dim, cfg.features
        self.steps, self.dim = f.future_steps, d
        self.points = max(EGO_POINTS, AGENT_POINTS, f.lane_points, f.crosswalk_points)
        self.input_embed = nn.Linear(3, d)
        self.subgraph = LocalSubgraph(cfg.encoder_layers, d)
        self.type_emb = nn.Embedding(NUM_TYPES, d)
        # the route (not in l5kit; nuPlan's port adds its route lanes as a polyline type): added to the
        # keys of on-route lanes
        self.route_emb = nn.Parameter(torch.randn(d))
        self.attn = nn.MultiheadAttention(d, cfg.heads, dropout=cfg.dropout)
        hidden = cfg.mlp_ratio * d
        self.head = nn.Sequential(nn.Linear(d, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                  nn.Linear(hidden, self.steps * 3))
        for layer in self.head:  # global_graph.py MLP.reset_parameters
            if isinstance(layer, nn.Linear):
                nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
                nn.init.zeros_(layer.bias)
        self.register_buffer("scale", target_scale(self.steps), persistent=False)
        self.register_buffer("ego_std", torch.tensor(EGO_STD), persistent=False)
        self.register_buffer("other_std", torch.tensor(OTHER_STD), persistent=False)
        self.register_buffer("pos", sinusoid(self.points, d), persistent=False)

    def embed(self, scene: PolylineScene) -> tuple[Tensor, Tensor]:
        """Tokens (B, N, D) ordered [ego, agents, lanes, crosswalks] and which polylines are real (B, N)."""
        def flat(xy: Tensor) -> Tensor:  # map points get a zero θ channel (l5kit zeroes its light channel)
            return torch.cat([xy, torch.zeros_like(xy[..., :1])], dim=-1)

        lane_ok = scene.lane_valid.unsqueeze(-1).expand(scene.lanes.shape[:-1])
        walk_ok = scene.crosswalk_valid.unsqueeze(-1).expand(scene.crosswalks.shape[:-1])
        pad = AGENT_POINTS - EGO_POINTS  # the ego's polyline is shorter than an agent's: invalid zeros
        ego = F.pad(scene.ego / self.ego_std, (0, 0, 0, pad)).unsqueeze(1)
        ego_ok = F.pad(scene.ego_valid, (0, pad)).unsqueeze(1)
        parts = [(torch.cat([ego, scene.agents / self.other_std], dim=1), torch.cat([ego_ok, scene.agent_valid], 1)),
                 (flat(scene.lanes) / self.other_std, lane_ok), (flat(scene.crosswalks) / self.other_std, walk_ok)]
        tokens = torch.cat([self.subgraph(self.input_embed(x) + self.pos[: x.shape[2]], ok) for x, ok in parts], 1)
        tokens = F.normalize(tokens, dim=-1) * math.sqrt(self.dim)  # (B, N, D)
        real = torch.cat([ok.any(-1) for _, ok in parts], dim=1)
        real[:, 0] = True  # the ego is always a key (open_loop_model.py: invalid_polys[:, 0] = 0)
        return tokens, real

    def keys(self, batch: PlanningBatch) -> Tensor:
        """(B, N, D) what the keys add to the tokens: the type embedding, + the route's on on-route lanes."""
        emb = self.type_emb(polyline_types(batch))
        a = batch.agent_type.shape[1]
        route = torch.zeros(emb.shape[:2], dtype=emb.dtype, device=emb.device)
        route[:, 1 + a:1 + a + batch.lane_on_route.shape[1]] = (batch.lane_on_route & batch.lane_valid).to(emb.dtype)
        return emb + route.unsqueeze(-1) * self.route_emb

    def plan(self, tokens: Tensor, real: Tensor, keys: Tensor) -> Tensor:
        q = tokens[:, :1].transpose(0, 1)  # (1, B, D): l5kit's attention is sequence-first
        kv = tokens.transpose(0, 1)
        out = self.attn(q, kv + keys.transpose(0, 1), kv, key_padding_mask=~real, need_weights=False)[0][0]
        raw = self.head(out).unflatten(-1, (self.steps, 3))  # (B, T, 3)
        heading = torch.cumsum(YAW_LIMIT * torch.tanh(raw[..., 2]), dim=-1)
        return torch.cat([raw[..., 0:2] * self.scale, heading.unsqueeze(-1)], dim=-1)

    def forward(self, scene: PolylineScene, keys: Tensor) -> Tensor:
        tokens, real = self.embed(scene)
        return self.plan(tokens, real, keys)
