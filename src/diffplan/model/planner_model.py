"""The PLUTO-style planner (paper §III-D, SPEC §6), top to bottom.

Shapes: B batch, A agents, H history steps, L lanes, P lane points, C crosswalks, Q crosswalk
points, R reference lines, S reference points, M longitudinal modes, T = 80 future steps,
N scene tokens (1 + A + L + C), D model width, N_sem semantic tokens.

    PlanningBatch ─┬─ ego state ──────── EgoEncoder ─────┐
                   ├─ agent histories ── AgentEncoder ───┤ + type + Fourier(x, y, θ)
                   ├─ lane polylines ─── LaneEncoder ────┤ ──▶ Transformer encoder ──▶ scene (B, N, D)
                   └─ crosswalks ─────── CrosswalkEncoder┘
    scene ──▶ agent tokens ──▶ prediction head ──▶ (B, A, T, 3)
    scene ──▶ ego token ──▶ reference-free head ──▶ (B, T, 4)
    reference lines × M longitudinal queries ──▶ R·M queries ──▶ decoder layers:
        across lines, across modes, q += CrossAttn(q, scene) + g^l · CrossAttn(q, F_sem)   (Eq. 10)
        ──▶ trajectory head (B, R, M, T, 4) and score head (B, R, M)

Everything is in the planning subject's frame (box centre at t = 0, x along its heading).
Trajectories are (x, y, θ, v); headings are predicted as (cos, sin) and returned as θ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffplan.errors import DataError
from diffplan.features.batch import PlanningBatch
from diffplan.model.config import PlannerModelConfig
from diffplan.scenario.datatypes import DT

if TYPE_CHECKING:
    from diffplan.model.diffusion_planner import DiffusionPlanner
    from diffplan.model.optimizer.from_batch import BatchRefiner
    from diffplan.model.plantf import PlanTF
    from diffplan.model.urbandriver import UrbanDriver

INVALID_SCORE = -1e6  #: score of a query on a padded reference line (finite, so softmax/CE stay finite)
TOKEN_TYPES = 4  # ego, agent, lane, crosswalk
#: how the losses pick the target query: "reference" (PLUTO: the expert endpoint's reference line and
#: arc-length bin) or "winner" (PlanTF: the mode closest to the expert, winner takes all)
TargetRule = Literal["reference", "winner"]


# ----------------------------------------------------------------------------- outputs
@dataclass(frozen=True, eq=False)
class SceneEncoding:
    """Encoder output: tokens (B, N, D) ordered [ego, agents, lanes, crosswalks]; mask (B, N) True = real."""

    tokens: Tensor
    mask: Tensor
    num_agents: int

    @property
    def ego(self) -> Tensor:  # (B, D)
        return self.tokens[:, 0]

    @property
    def agents(self) -> Tensor:  # (B, A, D)
        return self.tokens[:, 1:1 + self.num_agents]


@dataclass(frozen=True, eq=False)
class PlannerOutput:
    """The same fields in train and eval mode.

    trajectories (B, R, M, T, 4) x, y, θ, v per query (zeros on padded lines); scores (B, R, M)
    logits, ``INVALID_SCORE`` on padded lines; ref_free (B, T, 4) from the ego token; prediction
    (B, A, T, 3) x, y, θ per agent; best (B, T, 4) the highest-score query, or ref_free for a
    sample without any reference line; best_index (B,) flat index r·M + m, -1 for the fallback;
    scene_tokens (B, N, D) and scene_mask (B, N) for the LLM branch; target_rule (``TargetRule``)
    how the losses choose the query the expert supervises.
    """

    trajectories: Tensor
    scores: Tensor
    ref_free: Tensor
    prediction: Tensor
    best: Tensor
    best_index: Tensor
    scene_tokens: Tensor
    scene_mask: Tensor
    target_rule: TargetRule = "reference"


# ----------------------------------------------------------------------------- input checks
# float field -> the masks whose AND says where it is real (empty: always real)
_MASKS: dict[str, tuple[str, ...]] = {
    "ego_state": (), "ego_size": (), "ego_history": ("ego_history_valid",), "agent_history": ("agent_valid",),
    "agent_future": ("agent_future_valid",), "lane_points": ("lane_valid",),
    "lane_speed_limit": ("lane_valid", "lane_has_speed_limit"), "crosswalk_points": ("crosswalk_valid",),
    "ref_points": ("ref_point_valid",), "ref_heading": ("ref_point_valid",), "ref_speed_limit": ("ref_point_valid",),
    "ego_future": ("ego_future_valid",),
}


def sanitize_batch(batch: PlanningBatch) -> PlanningBatch:
    """The defined behaviour for non-finite features: padding (mask False) is zeroed whatever it
    holds; a NaN/inf at a real entry raises ``DataError`` naming the field."""
    changed: dict[str, Tensor] = {}
    for name, mask_names in _MASKS.items():
        x = getattr(batch, name)
        bad = ~torch.isfinite(x)
        real = torch.ones_like(bad)
        for mask_name in mask_names:
            mask = getattr(batch, mask_name)
            real = real & mask.reshape(mask.shape + (1,) * (x.dim() - mask.dim())).expand_as(x)
        if bool((bad & real).any()):
            raise DataError("PlanningBatch", name, f"{int((bad & real).sum())} non-finite values",
                            "NaN/inf at entries whose mask is True (padding may hold anything)")
        if mask_names:
            changed[name] = torch.where(real, x, torch.zeros((), dtype=x.dtype, device=x.device))
    kw = {f.name: changed.get(f.name, getattr(batch, f.name)) for f in fields(batch)}
    return PlanningBatch(**kw)


# ----------------------------------------------------------------------------- building blocks
def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


class DropPath(nn.Module):
    """Stochastic depth: drop a whole residual branch per sample in training."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.rand((x.shape[0],) + (1,) * (x.dim() - 1), device=x.device) >= self.p
        return x * keep / (1.0 - self.p)


class FourierEmbedding(nn.Module):
    """(..., K) continuous inputs -> (..., D): learnable frequencies per input, [cos, sin, x]
    through one small MLP per input, summed."""

    def __init__(self, num_inputs: int, dim: int, bands: int) -> None:
        super().__init__()
        self.freqs = nn.Parameter(torch.randn(num_inputs, bands) * 0.1)
        self.mlps = nn.ModuleList(mlp(2 * bands + 1, dim, dim) for _ in range(num_inputs))
        self.out = nn.Sequential(nn.LayerNorm(dim), nn.ReLU(), nn.Linear(dim, dim))

    def forward(self, x: Tensor) -> Tensor:
        phase = x.unsqueeze(-1) * self.freqs * (2 * math.pi)  # (..., K, bands)
        feats = torch.cat([phase.cos(), phase.sin(), x.unsqueeze(-1)], dim=-1)  # (..., K, 2·bands + 1)
        emb = sum(m(feats[..., k, :]) for k, m in enumerate(self.mlps))  # (..., D)
        return self.out(emb)


class PointsEncoder(nn.Module):
    """PointNet over a polyline: (N, P, C) with mask (N, P) -> (N, D); a polyline without a
    single real point encodes to zeros."""

    def __init__(self, channels: int, dim: int) -> None:
        super().__init__()
        self.first = mlp(channels, dim, dim)
        self.second = mlp(2 * dim, dim, dim)

    @staticmethod
    def _pool(x: Tensor, mask: Tensor) -> Tensor:  # (N, P, D), (N, P) -> (N, D)
        pooled = x.masked_fill(~mask.unsqueeze(-1), float("-inf")).amax(dim=-2)
        return torch.where(mask.any(-1, keepdim=True), pooled, torch.zeros_like(pooled))

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        h = self.first(x)  # (N, P, D)
        g = self._pool(h, mask)  # (N, D)
        h = self.second(torch.cat([h, g.unsqueeze(-2).expand_as(h)], dim=-1))  # (N, P, D)
        return self._pool(h, mask)


def _encode_polylines(enc: PointsEncoder, x: Tensor, mask: Tensor) -> Tensor:
    """(B, K, P, C), (B, K, P) -> (B, K, D) through a PointsEncoder on the flattened polylines."""
    b, k, p, c = x.shape
    out: Tensor = enc(x.reshape(b * k, p, c), mask.reshape(b * k, p))
    return out.reshape(b, k, out.shape[-1])


def _segment_vectors(points: Tensor) -> Tensor:
    """(..., P, 2) -> (..., P, 2): the vector to the next point (the last one repeats)."""
    d = points[..., 1:, :] - points[..., :-1, :]
    return torch.cat([d, d[..., -1:, :]], dim=-2) if d.shape[-2] else torch.zeros_like(points)


def _heading_of(vec: Tensor) -> Tensor:
    return torch.atan2(vec[..., 1], vec[..., 0])


def _angle(cos_sin: Tensor) -> Tensor:
    return torch.atan2(cos_sin[..., 1], cos_sin[..., 0])


class EncoderBlock(nn.Module):
    """Pre-norm transformer layer with key padding and stochastic depth."""

    def __init__(self, cfg: PlannerModelConfig, drop_path: float) -> None:
        super().__init__()
        d = cfg.dim
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, d * cfg.mlp_ratio), nn.ReLU(), nn.Dropout(cfg.dropout),
                                 nn.Linear(d * cfg.mlp_ratio, d))
        self.drop = DropPath(drop_path)

    def forward(self, x: Tensor, padding: Tensor) -> Tensor:  # (B, N, D), (B, N) True = padded
        h = self.norm1(x)
        x = x + self.drop(self.attn(h, h, h, key_padding_mask=padding, need_weights=False)[0])
        return x + self.drop(self.ffn(self.norm2(x)))


# ----------------------------------------------------------------------------- scene encoders
class EgoEncoder(nn.Module):
    """ego_state (B, 7) + ego_size (B, 2) -> (B, D). In training the kinematic state (v, a, yaw
    rate, steering) is hidden per sample with prob. ``ego_state_dropout`` (PlanTF/PLUTO: stops
    the planner from copying its own speed); a flag channel tells the MLP it is hidden."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        self.p = cfg.ego_state_dropout
        self.net = mlp(7, cfg.dim, cfg.dim)

    def forward(self, state: Tensor, size: Tensor) -> Tensor:
        kin = state[:, 3:7]  # (B, 4) v, a, yaw_rate, steering
        hidden = torch.zeros_like(kin[:, :1])
        if self.training and self.p > 0:
            hidden = (torch.rand_like(hidden) < self.p).to(kin.dtype)
            kin = kin * (1.0 - hidden)
        return self.net(torch.cat([kin, hidden, size], dim=-1))


class AgentEncoder(nn.Module):
    """agent_history (B, A, H, 7) -> (B, A, D): per-step position relative to the agent's latest
    real pose, heading (cos, sin), velocity, size, time; PointNet over the real steps; + type."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        self.points = PointsEncoder(9, cfg.dim)
        self.type_emb = nn.Embedding(cfg.agent_types, cfg.dim)

    def forward(self, hist: Tensor, valid: Tensor, types: Tensor, pose: Tensor) -> Tensor:
        b, a, h, _ = hist.shape
        t = torch.linspace(-1.0, 0.0, h, device=hist.device, dtype=hist.dtype).expand(b, a, h)
        feats = torch.cat([hist[..., 0:2] - pose[..., None, 0:2], hist[..., 2:3].cos(), hist[..., 2:3].sin(),
                           hist[..., 3:7], t.unsqueeze(-1)], dim=-1)  # (B, A, H, 9)
        x = _encode_polylines(self.points, feats, valid)  # (B, A, D)
        return x + self.type_emb(types.clamp(0, self.type_emb.num_embeddings - 1))


def agent_futures(raw: Tensor, batch: PlanningBatch, cfg: PlannerModelConfig) -> Tensor:
    """A prediction head's output (B, A, T·4) -> (B, A, T, 3) absolute x, y, θ in the subject
    frame (the head predicts offsets from each agent's pose)."""
    pose = agent_pose(batch.agent_history, batch.agent_valid)  # (B, A, 3)
    out = raw.unflatten(-1, (cfg.features.future_steps, 4))
    xy = out[..., 0:2] * cfg.position_scale + pose[:, :, None, 0:2]
    theta = _angle(out[..., 2:4]) + pose[:, :, None, 2]
    theta = torch.remainder(theta + math.pi, 2 * math.pi) - math.pi
    return torch.cat([xy, theta.unsqueeze(-1)], dim=-1)


def speeds_from_positions(xy: Tensor, dt: float = DT) -> Tensor:
    """A plan's positions (B, T, 2) at steps 1..T -> speeds (B, T): the distance from the previous
    position (before the first: the origin, where the subject is now) over ``dt``, as nuPlan's
    transform_predictions_to_states derives velocities (for planners that predict no speed)."""
    prev = torch.cat([torch.zeros_like(xy[:, :1]), xy[:, :-1]], dim=1)
    return torch.linalg.norm(xy - prev, dim=-1) / dt


def agent_pose(hist: Tensor, valid: Tensor) -> Tensor:
    """(B, A, H, 7), (B, A, H) -> (B, A, 3) x, y, heading at each agent's latest real step."""
    h = hist.shape[2]
    steps = torch.arange(h, device=hist.device).expand_as(valid)
    last = torch.where(valid, steps, torch.zeros_like(steps)).amax(dim=-1)  # (B, A)
    idx = last[..., None, None].expand(*last.shape, 1, hist.shape[-1])
    return hist.gather(2, idx).squeeze(2)[..., 0:3]


class LaneEncoder(nn.Module):
    """lane_points (B, L, 3, P, 2) centre/left/right -> (B, L, D) + embeddings of kind, on-route,
    light and speed limit (Fourier; a learned vector when the limit is unknown)."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        d = cfg.dim
        self.points = PointsEncoder(10, d)
        self.kind_emb = nn.Embedding(cfg.lane_kinds, d)
        self.route_emb = nn.Embedding(2, d)
        self.light_emb = nn.Embedding(cfg.light_states, d)
        self.speed_emb = FourierEmbedding(1, d, cfg.fourier_bands)
        self.unknown_speed = nn.Parameter(torch.zeros(d))

    def forward(self, batch: PlanningBatch, pose: Tensor) -> Tensor:
        centre, left, right = batch.lane_points.unbind(dim=2)  # (B, L, P, 2) each
        vec = _segment_vectors(centre)
        heading = _heading_of(vec)
        feats = torch.cat([centre - pose[..., None, 0:2], vec, heading.cos().unsqueeze(-1),
                           heading.sin().unsqueeze(-1), left - centre, right - centre], dim=-1)  # (B, L, P, 10)
        mask = batch.lane_valid.unsqueeze(-1).expand(feats.shape[:-1])
        x = _encode_polylines(self.points, feats, mask)  # (B, L, D)
        speed = self.speed_emb(batch.lane_speed_limit.unsqueeze(-1))  # (B, L, D)
        speed = torch.where(batch.lane_has_speed_limit.unsqueeze(-1), speed, self.unknown_speed)
        return (x + self.kind_emb(batch.lane_kind.clamp(0, self.kind_emb.num_embeddings - 1))
                + self.route_emb(batch.lane_on_route.long()) + speed
                + self.light_emb(batch.lane_light.clamp(0, self.light_emb.num_embeddings - 1)))


def lane_pose(lane_points: Tensor) -> Tensor:
    """(B, L, 3, P, 2) -> (B, L, 3): the centreline's middle point and its direction there."""
    centre = lane_points[:, :, 0]
    mid = centre.shape[-2] // 2
    vec = _segment_vectors(centre)[..., mid, :]
    return torch.cat([centre[..., mid, :], _heading_of(vec).unsqueeze(-1)], dim=-1)


class CrosswalkEncoder(nn.Module):
    """crosswalk_points (B, C, Q, 2) closed polygons -> (B, C, D)."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        self.points = PointsEncoder(6, cfg.dim)

    def forward(self, pts: Tensor, valid: Tensor, pose: Tensor) -> Tensor:
        vec = torch.roll(pts, -1, dims=-2) - pts  # edges of the closed polygon
        heading = _heading_of(vec)
        feats = torch.cat([pts - pose[..., None, 0:2], vec, heading.cos().unsqueeze(-1),
                           heading.sin().unsqueeze(-1)], dim=-1)  # (B, C, Q, 6)
        return _encode_polylines(self.points, feats, valid.unsqueeze(-1).expand(feats.shape[:-1]))


def crosswalk_pose(pts: Tensor) -> Tensor:
    """(B, C, Q, 2) -> (B, C, 3): centroid and the direction of the first edge."""
    vec = pts[..., 1, :] - pts[..., 0, :] if pts.shape[-2] > 1 else torch.zeros_like(pts[..., 0, :])
    return torch.cat([pts.mean(dim=-2), _heading_of(vec).unsqueeze(-1)], dim=-1)


# ----------------------------------------------------------------------------- decoder
class GatedCrossAttention(nn.Module):
    """CrossAttn(q, F_sem) scaled by a learnable gate that starts at zero (Eq. 10).

    ``gate=None`` (M3*) adds the attention unscaled. A per-head gate scales each head before the
    (bias-free) output projection, so a zero gate gives an exactly zero update either way.
    Samples without a single real semantic token get a zero update.
    """

    def __init__(self, dim: int, heads: int, gated: bool, per_head: bool, dropout: float) -> None:
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.norm = nn.LayerNorm(dim)
        self.q, self.kv = nn.Linear(dim, dim), nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim, bias=not (gated and per_head))
        self.per_head = per_head
        self.gate = nn.Parameter(torch.zeros(heads if per_head else 1)) if gated else None

    def forward(self, q: Tensor, sem: Tensor, sem_mask: Tensor) -> Tensor:  # (B, K, D), (B, N_sem, D), (B, N_sem)
        b, k, d = q.shape
        hd = d // self.heads
        query = self.q(self.norm(q)).view(b, k, self.heads, hd).transpose(1, 2)  # (B, h, K, hd)
        key, value = self.kv(sem).view(b, -1, 2, self.heads, hd).permute(2, 0, 3, 1, 4)  # (B, h, N_sem, hd) each
        any_real = sem_mask.any(-1)  # (B,)
        safe = sem_mask | ~any_real[:, None]  # attend to something, zeroed below
        att = F.scaled_dot_product_attention(query, key, value, attn_mask=safe[:, None, None, :],
                                             dropout_p=self.dropout if self.training else 0.0)  # (B, h, K, hd)
        if self.gate is not None and self.per_head:
            att = att * self.gate.view(1, -1, 1, 1)
        out = self.out(att.transpose(1, 2).reshape(b, k, d))
        if self.gate is not None and not self.per_head:
            out = out * self.gate
        return out * any_real.view(b, 1, 1).to(out.dtype)


class DecoderLayer(nn.Module):
    """One planning-decoder layer on queries (B, R, M, D)."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        d, h, p = cfg.dim, cfg.heads, cfg.dropout
        self.norm_r, self.norm_m, self.norm_s, self.norm_f = (nn.LayerNorm(d) for _ in range(4))
        self.line_attn = nn.MultiheadAttention(d, h, dropout=p, batch_first=True)
        self.mode_attn = nn.MultiheadAttention(d, h, dropout=p, batch_first=True)
        self.scene_attn = nn.MultiheadAttention(d, h, dropout=p, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, d * cfg.mlp_ratio), nn.ReLU(), nn.Dropout(p),
                                 nn.Linear(d * cfg.mlp_ratio, d))
        # the semantic branch exists only when the config has a semantic feature
        self.semantic = (GatedCrossAttention(d, h, cfg.semantic_gate, cfg.semantic_gate_per_head, p)
                         if cfg.semantic_dim > 0 else None)

    def forward(self, q: Tensor, line_padding: Tensor, m_pos: Tensor, scene: SceneEncoding,
                sem: Tensor | None, sem_mask: Tensor | None) -> Tensor:
        b, r, m, d = q.shape
        # attention across reference lines, for each mode
        x = q.transpose(1, 2).reshape(b * m, r, d)  # (B·M, R, D)
        h = self.norm_r(x)
        pad = line_padding.repeat_interleave(m, dim=0)  # (B·M, R)
        x = x + self.line_attn(h, h, h, key_padding_mask=pad, need_weights=False)[0]
        # attention across modes, for each reference line
        x = x.reshape(b, m, r, d).transpose(1, 2).reshape(b * r, m, d)  # (B·R, M, D)
        h = self.norm_m(x)
        x = x + self.mode_attn(h + m_pos, h + m_pos, h, need_weights=False)[0]
        # Query2Scene (+ the gated semantic branch, Eq. 10)
        x = x.reshape(b, r * m, d)  # (B, R·M, D)
        h = self.norm_s(x)
        update = self.scene_attn(h, scene.tokens, scene.tokens, key_padding_mask=~scene.mask, need_weights=False)[0]
        if self.semantic is not None and sem is not None and sem_mask is not None:
            update = update + self.semantic(x, sem, sem_mask)
        x = x + update
        x = x + self.ffn(self.norm_f(x))
        return x.reshape(b, r, m, d)


class TrajectoryHead(nn.Module):
    """(..., D) -> (..., T, 4) x, y, θ, v (heading through (cos, sin)). Raw outputs are scaled to
    metres and m/s so that an O(1) network output spans the 100 m of an 8 s plan from the start
    of training (unscaled, Adam needs hundreds of steps just to reach that range)."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        self.steps = cfg.features.future_steps
        self.net = mlp(cfg.dim, 2 * cfg.dim, self.steps * 5)
        self.register_buffer("scale", torch.tensor([cfg.position_scale, cfg.position_scale, 1.0, 1.0,
                                                    cfg.speed_scale]), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        out = self.net(x).unflatten(-1, (self.steps, 5)) * self.scale  # (..., T, 5) x, y, cos, sin, v
        return torch.cat([out[..., 0:2], _angle(out[..., 2:4]).unsqueeze(-1), out[..., 4:5]], dim=-1)


class PlanningDecoder(nn.Module):
    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        d, m = cfg.dim, cfg.num_modes
        self.num_modes = m
        self.ref_points = PointsEncoder(6, d)
        self.ref_pos = FourierEmbedding(3, d, cfg.fourier_bands)
        self.m_emb = nn.Parameter(torch.randn(m, d) * 0.5)  # longitudinal queries
        self.m_pos = nn.Parameter(torch.randn(1, m, d) * 0.02)  # positional code of each mode
        self.q_proj = nn.Linear(2 * d, d)
        self.sem_proj = nn.Linear(cfg.semantic_dim, d) if cfg.semantic_dim > 0 else None
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.decoder_layers))
        self.ego_proj = nn.Linear(2 * d, d)  # PLUTO's cat_x: every query also sees the ego token
        self.traj_head = TrajectoryHead(cfg)
        self.score_head = mlp(d, d, 1)

    def lateral_queries(self, batch: PlanningBatch, valid: Tensor) -> Tensor:
        """Reference lines (B, R, S, 2) -> (B, R, D)."""
        pts = batch.ref_points
        start = pts[:, :, 0]  # (B, R, 2)
        heading = batch.ref_heading
        feats = torch.cat([pts - start.unsqueeze(2), _segment_vectors(pts), heading.cos().unsqueeze(-1),
                           heading.sin().unsqueeze(-1)], dim=-1)  # (B, R, S, 6)
        point_mask = batch.ref_point_valid & valid.unsqueeze(-1)
        x = _encode_polylines(self.ref_points, feats, point_mask)
        return x + self.ref_pos(torch.cat([start, heading[:, :, 0:1]], dim=-1))

    def forward(self, batch: PlanningBatch, scene: SceneEncoding, valid: Tensor, sem: Tensor | None,
                sem_mask: Tensor | None) -> tuple[Tensor, Tensor]:
        b, r = valid.shape
        m, d = self.num_modes, scene.tokens.shape[-1]
        lat = self.lateral_queries(batch, valid)  # (B, R, D)
        q = self.q_proj(torch.cat([lat.unsqueeze(2).expand(b, r, m, d),
                                   self.m_emb.expand(b, r, m, d)], dim=-1))  # (B, R, M, D)
        # a sample without any real line attends over its padding (its queries are discarded)
        padding = ~valid & valid.any(-1, keepdim=True)  # (B, R)
        if sem is not None and self.sem_proj is not None:
            sem = self.sem_proj(sem)  # (B, N_sem, D)
        for layer in self.layers:
            q = layer(q, padding, self.m_pos, scene, sem, sem_mask)
        q = self.ego_proj(torch.cat([q, scene.ego[:, None, None].expand_as(q)], dim=-1))
        traj = self.traj_head(q)  # (B, R, M, T, 4)
        scores = self.score_head(q).squeeze(-1)  # (B, R, M)
        traj = torch.where(valid[:, :, None, None, None], traj, torch.zeros_like(traj))
        scores = scores.masked_fill(~valid.unsqueeze(-1), INVALID_SCORE)
        return traj, scores


# ----------------------------------------------------------------------------- the model
class PlannerModel(nn.Module):
    """The planner ``cfg.architecture`` names: PLUTO's (this file), PlanTF's (``model.plantf``, held
    as ``self.plantf``), Diffusion Planner's (``model.diffusion_planner``, held as ``self.diffusion``)
    or UrbanDriver's (``model.urbandriver``, held as ``self.urbandriver``); ``encode`` and ``decode``
    go to the one held."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.plantf: PlanTF | None = None
        self.diffusion: DiffusionPlanner | None = None
        self.urbandriver: UrbanDriver | None = None
        self.refinement: BatchRefiner | None = None  # M2's, built last (below); PlanTF and Diffusion Planner have none
        if cfg.architecture == "plantf":  # a lazy import: plantf builds on this file's blocks
            from diffplan.model.plantf import PlanTF

            self.plantf = PlanTF(cfg)
            self.apply(_init_weights)
            return
        if cfg.architecture == "diffusion":  # initialised by its own rule (diffusion_planner._init_weights)
            from diffplan.model.diffusion_planner import DiffusionPlanner

            self.diffusion = DiffusionPlanner(cfg)
            return
        if cfg.architecture == "urbandriver":  # initialised as l5kit's (urbandriver.network)
            from diffplan.model.urbandriver import UrbanDriver

            self.urbandriver = UrbanDriver(cfg)
            return
        d = cfg.dim
        self.ego_encoder = EgoEncoder(cfg)
        self.agent_encoder = AgentEncoder(cfg)
        self.lane_encoder = LaneEncoder(cfg)
        self.crosswalk_encoder = CrosswalkEncoder(cfg)
        self.type_emb = nn.Embedding(TOKEN_TYPES, d)
        self.pos_emb = FourierEmbedding(3, d, cfg.fourier_bands)
        rates = torch.linspace(0.0, cfg.drop_path, cfg.encoder_layers).tolist()
        self.encoder = nn.ModuleList(EncoderBlock(cfg, p) for p in rates)
        self.encoder_norm = nn.LayerNorm(d)
        self.prediction_head = mlp(d, 2 * d, cfg.features.future_steps * 4)
        self.ref_free_head = TrajectoryHead(cfg)
        self.decoder = PlanningDecoder(cfg)
        self.apply(_init_weights)
        # M2: the cost-weight network + LM refinement (SPEC §7), after the init above, which would
        # overwrite the weight network's start at relative weights 1; absent without ``refine``
        if cfg.refine:
            from diffplan.model.optimizer.from_batch import BatchRefiner

            self.refinement = BatchRefiner(cfg)

    def encode(self, batch: PlanningBatch) -> SceneEncoding:
        """Scene tokens (B, N, D) and their mask; ``batch`` must be sanitised."""
        if self.plantf is not None:
            return self.plantf.encode(batch)
        if self.diffusion is not None:
            return self.diffusion.encode(batch)
        if self.urbandriver is not None:
            return self.urbandriver.encode(batch)
        b = batch.batch_size
        a_pose = agent_pose(batch.agent_history, batch.agent_valid)  # (B, A, 3)
        l_pose = lane_pose(batch.lane_points)  # (B, L, 3)
        c_pose = crosswalk_pose(batch.crosswalk_points)  # (B, C, 3)
        e_pose = torch.zeros(b, 1, 3, dtype=a_pose.dtype, device=a_pose.device)
        groups = [
            (self.ego_encoder(batch.ego_state, batch.ego_size).unsqueeze(1), e_pose,
             torch.ones(b, 1, dtype=torch.bool, device=a_pose.device)),
            (self.agent_encoder(batch.agent_history, batch.agent_valid, batch.agent_type, a_pose), a_pose,
             batch.agent_valid.any(-1)),
            (self.lane_encoder(batch, l_pose), l_pose, batch.lane_valid),
            (self.crosswalk_encoder(batch.crosswalk_points, batch.crosswalk_valid, c_pose), c_pose,
             batch.crosswalk_valid),
        ]
        x = torch.cat([g[0] + self.type_emb.weight[i] for i, g in enumerate(groups)], dim=1)  # (B, N, D)
        pose = torch.cat([g[1] for g in groups], dim=1)  # (B, N, 3)
        mask = torch.cat([g[2] for g in groups], dim=1)  # (B, N)
        pose = torch.cat([pose[..., 0:2], torch.remainder(pose[..., 2:3] + math.pi, 2 * math.pi) - math.pi], -1)
        x = x + self.pos_emb(pose)
        for block in self.encoder:
            x = block(x, ~mask)
        return SceneEncoding(tokens=self.encoder_norm(x), mask=mask, num_agents=batch.agent_history.shape[1])

    def predict_agents(self, batch: PlanningBatch, scene: SceneEncoding) -> Tensor:
        """(B, A, T, 3) absolute x, y, θ in the subject frame (offsets from each agent's pose)."""
        return agent_futures(self.prediction_head(scene.agents), batch, self.cfg)

    def decode(self, batch: PlanningBatch, scene: SceneEncoding, semantic: Tensor | None = None,
               semantic_mask: Tensor | None = None) -> PlannerOutput:
        if self.plantf is not None:  # no semantic branch (the config refuses semantic_dim > 0)
            return self.plantf.decode(batch, scene)
        if self.diffusion is not None:  # nor here
            return self.diffusion.decode(batch, scene)
        if self.urbandriver is not None:  # nor here; in training it unrolls the policy (model.urbandriver.planner)
            return self.urbandriver.decode(batch, scene)
        b, m = batch.batch_size, self.cfg.num_modes
        steps = self.cfg.features.future_steps
        valid = batch.ref_valid & batch.ref_point_valid.any(-1)  # (B, R)
        if semantic is not None and semantic_mask is None:
            semantic_mask = torch.ones(semantic.shape[:2], dtype=torch.bool, device=semantic.device)
        if valid.shape[1] > 0:
            traj, scores = self.decoder(batch, scene, valid, semantic, semantic_mask)
        else:
            traj = scene.tokens.new_zeros(b, 0, m, steps, 4)
            scores = scene.tokens.new_zeros(b, 0, m)
        ref_free = self.ref_free_head(scene.ego)  # (B, T, 4)
        flat = scores.reshape(b, -1)
        has_line = valid.any(-1)  # (B,)
        if flat.shape[1] > 0:
            idx = flat.argmax(-1)
            chosen = traj.reshape(b, -1, steps, 4)[torch.arange(b, device=idx.device), idx]
        else:
            idx = torch.zeros(b, dtype=torch.long, device=scores.device)
            chosen = ref_free
        best = torch.where(has_line[:, None, None], chosen, ref_free)
        best_index = torch.where(has_line, idx, torch.full_like(idx, -1))
        return PlannerOutput(trajectories=traj, scores=scores, ref_free=ref_free,
                             prediction=self.predict_agents(batch, scene), best=best, best_index=best_index,
                             scene_tokens=scene.tokens, scene_mask=scene.mask)

    def forward(self, batch: PlanningBatch, semantic: Tensor | None = None,
                semantic_mask: Tensor | None = None) -> PlannerOutput:
        """``semantic`` (B, N_sem, D_sem) with mask (B, N_sem) is F_sem; ignored when the config has
        no semantic branch (``semantic_dim`` = 0)."""
        if semantic is not None:
            if self.cfg.semantic_dim == 0:
                semantic, semantic_mask = None, None
            elif semantic.shape[-1] != self.cfg.semantic_dim:
                raise DataError("semantic", "shape", tuple(semantic.shape), f"last dim must be {self.cfg.semantic_dim}")
            elif not bool(torch.isfinite(semantic).all()):
                raise DataError("semantic", "values", "non-finite", "F_sem holds NaN/inf")
        batch = sanitize_batch(batch)
        return self.decode(batch, self.encode(batch), semantic, semantic_mask)


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, std=0.02)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
