"""Diffusion Planner (Zheng et al., "Diffusion-Based Planning for Autonomous Driving with Flexible
Guidance", ICLR 2025; ZhengYinan-AIR/Diffusion-Planner) on our features.

``PlannerModelConfig.architecture = "diffusion"`` makes ``PlannerModel`` hold this network; its
output is a ``DiffusionOutput``, a ``PlannerOutput`` that training, ``LearnedPlanner`` and
``post=pdm`` take unchanged. What is Diffusion Planner's and what is ours: docs/baselines.md.

Shapes: B batch, A agents, H history steps, L lanes, P = 1 + N the ego and its N nearest agents,
K = 1 + T the current state and T future steps, D model width.

    agent histories ── Mixer ──┐ + Linear(x, y, cos θ, sin θ, token type)
    lane polylines ─── Mixer ──┘ ──▶ self-attention fusion ──▶ context (B, A + L, D)
    on-route lanes ─── Mixer ──▶ route (B, D) ─┐
    diffusion time t ── sinusoid + MLP ────────┴▶ y = route + time (the adaLN condition)
    x_t (B, P, K, 4) ──▶ DiT blocks (adaLN-Zero self-attention across the P agents, cross-attention
        to the context) ──▶ x̂_0 (B, P, K, 4)

What is denoised: every agent's (x, y, cos θ, sin θ) over the current state and T future steps,
normalised as (x - 10) / 20, y / 20 (the public code's normalization.json); slot 0 is the current
state, never noised and re-imposed after every solver step. The diffusion is the linear VP-SDE
(β from 0.1 to 20 over t ∈ [0, 1]); the network predicts x_0 (``x_start``), trained by the squared
error to the clean futures at t ~ U(1e-3, 1) (model.losses.denoising_losses). Inference solves the
probability-flow ODE from t = 1 to 1e-3 with multistep DPM-Solver++ of order 2 on steps uniform in
log-SNR, then denoises to 0 (``diffusion_steps`` + 1 network calls), from x_T ~ N(0, 0.5²) drawn
with a generator seeded by ``diffusion_seed``: every call starts from the same noise, so a
planner step is a deterministic function of its features. No guidance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from diffplan.features.batch import PlanningBatch
from diffplan.model.config import PlannerModelConfig
from diffplan.model.planner_model import DropPath, PlannerOutput, SceneEncoding, agent_pose, speeds_from_positions
from diffplan.scenario.datatypes import DT

BETA_MIN, BETA_MAX = 0.1, 20.0  #: the linear VP-SDE's β(t) (sde.py VPSDE_linear, NoiseScheduleVP 'linear')
T_MIN = 1e-3  #: the smallest diffusion time: training draws t ~ U(T_MIN, 1), the solver ends there (1 / N, N = 1000)
STATE_MEAN = (10.0, 0.0, 0.0, 0.0)  #: normalization.json "ego"/"neighbor": x, y, cos, sin
STATE_STD = (20.0, 20.0, 1.0, 1.0)
PRIOR_STD = 0.5  #: x_T's noise scale (decoder.py: torch.randn(...) * 0.5)
TIME_FREQUENCIES = 256  #: TimestepEmbedder's sinusoid size
POS_TYPES = 3  #: the position embedding's token type one-hot: agent, static object, lane
LOWER_ORDER_FINAL_BELOW = 10  #: with fewer solver steps the last one is first order (sample(lower_order_final=True))

#: a data-prediction denoiser: (x_t (B, ...), t (B,)) -> x̂_0 (B, ...)
Denoiser = Callable[[Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class Widths:
    """The inner widths the public code fixes for its hidden size 192 (encoder.py: Mixer channels
    128, tokens 64; decoder.py RouteEncoder: 64, 32; the DiT's input MLP hidden 512), scaled with the
    model width D (exactly those at D = 192) so a tiny model is tiny throughout; multiples of 8."""

    channels: int
    tokens: int
    route_channels: int
    route_tokens: int
    preproj: int

    @staticmethod
    def for_dim(dim: int) -> Widths:
        def scaled(per_192: int) -> int:
            return 8 * max(1, round(dim * per_192 / 192 / 8))

        return Widths(scaled(128), scaled(64), scaled(64), scaled(32), scaled(512))


# ----------------------------------------------------------------------------- the VP-SDE
def log_alpha(t: Tensor) -> Tensor:
    """log α_t of the linear VP-SDE: -¼ t² (β_max - β_min) - ½ t β_min."""
    return -0.25 * t**2 * (BETA_MAX - BETA_MIN) - 0.5 * t * BETA_MIN


def alpha_sigma(t: Tensor) -> tuple[Tensor, Tensor]:
    """α_t and σ_t = √(1 - α_t²): x_t = α_t x_0 + σ_t ε."""
    la = log_alpha(t)
    return la.exp(), torch.sqrt(-torch.expm1(2.0 * la))


def log_snr(t: Tensor) -> Tensor:
    """λ_t = log(α_t / σ_t), the half log-SNR DPM-Solver steps in."""
    la = log_alpha(t)
    return la - 0.5 * torch.log(-torch.expm1(2.0 * la))


def time_of_log_snr(lam: Tensor) -> Tensor:
    """The inverse of ``log_snr`` (the closed form of dpm_solver_pytorch NoiseScheduleVP.inverse_lambda)."""
    tmp = 2.0 * (BETA_MAX - BETA_MIN) * torch.logaddexp(-2.0 * lam, torch.zeros_like(lam))
    return tmp / (torch.sqrt(BETA_MIN**2 + tmp) + BETA_MIN) / (BETA_MAX - BETA_MIN)


def diffuse(x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
    """The forward process's closed form: x_t = α_t x_0 + σ_t ε, t (B,) broadcast over x0 (B, ...)."""
    a, s = alpha_sigma(t.reshape(-1, *([1] * (x0.dim() - 1))))
    return a * x0 + s * noise


# ----------------------------------------------------------------------------- DPM-Solver++
def solver_times(steps: int, device: torch.device | None = None) -> Tensor:
    """(steps + 1,) float64 times from 1 down to ``T_MIN``, uniform in log-SNR (skip_type 'logSNR')."""
    ends = torch.tensor([1.0, T_MIN], dtype=torch.float64, device=device)
    lam = log_snr(ends)
    return time_of_log_snr(torch.linspace(float(lam[0]), float(lam[1]), steps + 1, dtype=torch.float64,
                                          device=device))


def dpm_solver_pp(denoise: Denoiser, x: Tensor, steps: int, correct: Callable[[Tensor], Tensor] | None = None,
                  order: Literal[1, 2] = 2) -> Tensor:
    """Multistep DPM-Solver++ (Lu et al. 2022, "DPM-Solver++", Alg. 2) from x_1 to x̂_0.

    With λ = log(α/σ), h = λ_t - λ_s and the data predictions m_0 at s and m_1 at the time before:
    first order (DDIM) x_t = (σ_t / σ_s) x_s - α_t (e^{-h} - 1) m_0; second order subtracts
    ½ α_t (e^{-h} - 1) (m_0 - m_1) / r with r = (λ_s - λ_{s'}) / h. The first step is first order
    (no earlier prediction yet), then ``order``, except the last one when there are fewer than
    ``LOWER_ORDER_FINAL_BELOW`` steps (dpm_solver_pytorch's lower_order_final). After the last step
    the denoiser is called once more at ``T_MIN`` (denoise_to_zero). ``correct`` is applied after
    every step and to the result (the public code's correcting_xt_fn: the current state re-imposed)."""
    fix = correct if correct is not None else (lambda v: v)
    times = solver_times(steps, x.device)
    lam = log_snr(times)
    alphas, sigmas = alpha_sigma(times)

    def model(v: Tensor, i: int) -> Tensor:
        return denoise(v, times[i].to(v.dtype).expand(v.shape[0]))

    preds = [model(x, 0)]
    x = fix(x)
    for i in range(1, steps + 1):
        h = float(lam[i] - lam[i - 1])
        phi = math.expm1(-h)
        x_new = float(sigmas[i] / sigmas[i - 1]) * x - float(alphas[i]) * phi * preds[-1]
        if order == 2 and len(preds) == 2 and not (i == steps and steps < LOWER_ORDER_FINAL_BELOW):
            r = float(lam[i - 1] - lam[i - 2]) / h
            x_new = x_new - 0.5 * float(alphas[i]) * phi * (preds[-1] - preds[-2]) / r
        x = fix(x_new)
        if i < steps:
            preds = [*preds[-1:], model(x, i)]
    return fix(model(x, steps))


# ----------------------------------------------------------------------------- state representation
def _normalised_points(xy: Tensor) -> Tensor:
    """Positions (..., 2) in metres -> the observation normaliser's (x - 10) / 20, y / 20."""
    return (xy - xy.new_tensor(STATE_MEAN[:2])) / xy.new_tensor(STATE_STD[:2])


def normalise_state(xy: Tensor, heading: Tensor) -> Tensor:
    """(..., 2) positions and (...) headings -> (..., 4) normalised (x, y, cos θ, sin θ)."""
    return torch.cat([_normalised_points(xy), heading.cos().unsqueeze(-1), heading.sin().unsqueeze(-1)], dim=-1)


def denormalise_state(state: Tensor) -> tuple[Tensor, Tensor]:
    """(..., 4) normalised states -> positions (..., 2) in metres and headings (...)."""
    xy = state[..., 0:2] * state.new_tensor(STATE_STD[:2]) + state.new_tensor(STATE_MEAN[:2])
    return xy, torch.atan2(state[..., 3], state[..., 2])


def current_states(batch: PlanningBatch, neighbours: int) -> tuple[Tensor, Tensor]:
    """The denoised agents' current states (B, P, 4), normalised, and which exist now (B, P): the
    ego first (at the frame's origin), then the ``neighbours`` nearest agents; an agent not observed
    now is zeros (the public code's mask: all-zero current state)."""
    now = batch.agent_history[:, :neighbours, -1, 0:3]  # (B, N, 3) x, y, θ
    poses = torch.cat([torch.zeros_like(batch.agent_history[:, :1, -1, 0:3]), now], dim=1)  # (B, P, 3)
    present = batch.agent_valid[:, :neighbours, -1]  # (B, N)
    exists = torch.cat([torch.ones_like(present[:, :1]), present], dim=1)
    return normalise_state(poses[..., 0:2], poses[..., 2]) * exists.unsqueeze(-1).to(poses.dtype), exists


def clean_futures(batch: PlanningBatch, neighbours: int) -> tuple[Tensor, Tensor]:
    """The training target x_0 (B, P, T, 4), normalised, and where it is real (B, P, T): the ego's
    expert future and the neighbours' logged futures; zeros elsewhere (train_epoch.py, loss.py)."""
    ego, ego_valid = batch.ego_future[:, None, :, 0:3], batch.ego_future_valid[:, None]
    fut = batch.agent_future[:, :neighbours]
    valid = batch.agent_future_valid[:, :neighbours] & batch.agent_valid[:, :neighbours, -1:]
    both = torch.cat([ego, fut], dim=1)  # (B, P, T, 3)
    real = torch.cat([ego_valid, valid], dim=1)  # (B, P, T)
    state = normalise_state(both[..., 0:2], both[..., 2])
    return state * real.unsqueeze(-1).to(state.dtype), real


# ----------------------------------------------------------------------------- building blocks
def gelu_mlp(d_in: int, d_hidden: int, d_out: int, drop: float = 0.0, tanh: bool = False) -> nn.Sequential:
    """timm's ``Mlp``: Linear, GELU, Dropout, Linear, Dropout."""
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(approximate="tanh" if tanh else "none"), nn.Dropout(drop),
                         nn.Linear(d_hidden, d_out), nn.Dropout(drop))


class MixerBlock(nn.Module):
    """An MLP-Mixer block on (N, tokens, channels): a token-mixing and a channel-mixing MLP, each
    pre-normed and residual (mixer.py)."""

    def __init__(self, tokens: int, channels: int, drop: float) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(channels), nn.LayerNorm(channels)
        self.tokens_mlp = gelu_mlp(tokens, tokens, tokens, drop)
        self.channels_mlp = gelu_mlp(channels, channels, channels, drop)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.tokens_mlp(self.norm1(x).transpose(1, 2)).transpose(1, 2)
        return x + self.channels_mlp(self.norm2(x))


class MixerEncoder(nn.Module):
    """(N, V, C_in) points -> (N, C): a channel MLP per point, a token MLP from the V points to
    ``tokens`` tokens, ``depth`` Mixer blocks, the mean over the tokens (the public code's
    agent, lane and route encoders share this trunk)."""

    def __init__(self, c_in: int, points: int, channels: int, tokens: int, depth: int, drop: float) -> None:
        super().__init__()
        self.channel_pre = gelu_mlp(c_in, channels, channels)
        self.token_pre = gelu_mlp(points, tokens, tokens)
        self.blocks = nn.ModuleList(MixerBlock(tokens, channels, drop) for _ in range(depth))

    def forward(self, x: Tensor) -> Tensor:
        x = self.token_pre(self.channel_pre(x).transpose(1, 2)).transpose(1, 2)  # (N, tokens, C)
        for block in self.blocks:
            x = block(x)
        return x.mean(dim=1)


def _pos_features(xy: Tensor, heading: Tensor, kind: int) -> Tensor:
    """The position embedding's input (..., 7): normalised x, y, cos θ, sin θ and the token type one-hot."""
    one_hot = torch.zeros(*xy.shape[:-1], POS_TYPES, dtype=xy.dtype, device=xy.device)
    one_hot[..., kind] = 1.0
    return torch.cat([normalise_state(xy, heading), one_hot], dim=-1)


class AgentMixerEncoder(nn.Module):
    """agent_history (B, A, H, 7) -> (B, A, D) and the position features (B, A, 7): per step the
    normalised (x, y, cos θ, sin θ, vx, vy, width, length) and a valid flag through the Mixer
    trunk, + a type embedding, LayerNorm, MLP (AgentFusionEncoder); agents never observed are zeros."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        w = Widths.for_dim(cfg.dim)
        self.trunk = MixerEncoder(9, cfg.features.history_steps, w.channels, w.tokens, cfg.encoder_layers, cfg.dropout)
        self.type_emb = nn.Linear(cfg.agent_types, w.channels)
        self.norm = nn.LayerNorm(w.channels)
        self.project = gelu_mlp(w.channels, cfg.dim, cfg.dim, cfg.dropout)
        self.types = cfg.agent_types

    def forward(self, batch: PlanningBatch) -> tuple[Tensor, Tensor]:
        hist, valid = batch.agent_history, batch.agent_valid  # (B, A, H, 7), (B, A, H)
        b, a, h, _ = hist.shape
        feats = torch.cat([_normalised_points(hist[..., 0:2]), hist[..., 2:3].cos(), hist[..., 2:3].sin(),
                           hist[..., 3:5] / STATE_STD[0], hist[..., 6:7] / STATE_STD[0], hist[..., 5:6] / STATE_STD[0]],
                          dim=-1) * valid.unsqueeze(-1).to(hist.dtype)
        feats = torch.cat([feats, valid.unsqueeze(-1).to(feats.dtype)], dim=-1)  # (B, A, H, 9)
        x = self.trunk(feats.reshape(b * a, h, 9)).reshape(b, a, -1)
        types = nn.functional.one_hot(batch.agent_type.clamp(0, self.types - 1), self.types).to(x.dtype)
        x = self.project(self.norm(x + self.type_emb(types)))
        pose = agent_pose(hist, valid)  # (B, A, 3)
        return x * valid.any(-1, keepdim=True).to(x.dtype), _pos_features(pose[..., 0:2], pose[..., 2], 0)


def _lane_vectors(points: Tensor) -> Tensor:
    """(..., P, 2) -> (..., P, 2): each point's vector to the next one (the last repeats its predecessor's)."""
    d = points[..., 1:, :] - points[..., :-1, :]
    return torch.cat([d, d[..., -1:, :]], dim=-2)


class LaneMixerEncoder(nn.Module):
    """lane_points (B, L, 3, P, 2) -> (B, L, D) and the position features (B, L, 7): per point the
    normalised centre position, the vector to the next point and the left/right boundary offsets
    through the Mixer trunk, + speed-limit (a learned vector when unknown) and traffic-light
    embeddings, LayerNorm, MLP (LaneFusionEncoder); padded lanes are zeros."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        w = Widths.for_dim(cfg.dim)
        self.trunk = MixerEncoder(8, cfg.features.lane_points, w.channels, w.tokens, cfg.encoder_layers, cfg.dropout)
        self.speed_emb = nn.Linear(1, w.channels)
        self.unknown_speed = nn.Embedding(1, w.channels)
        self.light_emb = nn.Linear(cfg.light_states, w.channels)
        self.norm = nn.LayerNorm(w.channels)
        self.project = gelu_mlp(w.channels, cfg.dim, cfg.dim, cfg.dropout)
        self.lights = cfg.light_states

    def forward(self, batch: PlanningBatch) -> tuple[Tensor, Tensor]:
        centre, left, right = batch.lane_points.unbind(dim=2)  # (B, L, P, 2) each
        b, n, p, _ = centre.shape
        vec = _lane_vectors(centre)
        feats = torch.cat([_normalised_points(centre), vec / STATE_STD[0], (left - centre) / STATE_STD[0],
                           (right - centre) / STATE_STD[0]], dim=-1)  # (B, L, P, 8)
        x = self.trunk(feats.reshape(b * n, p, 8)).reshape(b, n, -1)
        speed = self.speed_emb(batch.lane_speed_limit.unsqueeze(-1) / STATE_STD[0])
        speed = torch.where(batch.lane_has_speed_limit.unsqueeze(-1), speed, self.unknown_speed.weight[0])
        light = nn.functional.one_hot(batch.lane_light.clamp(0, self.lights - 1), self.lights).to(x.dtype)
        x = self.project(self.norm(x + speed + self.light_emb(light)))
        mid = p // 2
        heading = torch.atan2(vec[..., mid, 1], vec[..., mid, 0])
        return x * batch.lane_valid.unsqueeze(-1).to(x.dtype), _pos_features(centre[..., mid, :], heading, 2)


class RouteEncoder(nn.Module):
    """The on-route lanes -> (B, D), the DiT's condition: the normalised centre points and vectors
    of every on-route lane (other lanes are zeros), all L·P points as the tokens of one Mixer block,
    mean-pooled, LayerNorm, MLP (decoder.py RouteEncoder); zeros for a sample without a route lane."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        w = Widths.for_dim(cfg.dim)
        points = cfg.features.num_lanes * cfg.features.lane_points
        self.trunk = MixerEncoder(4, points, w.route_channels, w.route_tokens, 1, cfg.dropout)
        self.norm = nn.LayerNorm(w.route_channels)
        self.project = gelu_mlp(w.route_channels, cfg.dim, cfg.dim, cfg.dropout)

    def forward(self, batch: PlanningBatch) -> Tensor:
        centre = batch.lane_points[:, :, 0]  # (B, L, P, 2)
        route = (batch.lane_valid & batch.lane_on_route).to(centre.dtype)[..., None, None]  # (B, L, 1, 1)
        feats = torch.cat([_normalised_points(centre), _lane_vectors(centre) / STATE_STD[0]], dim=-1) * route
        x = self.project(self.norm(self.trunk(feats.flatten(1, 2))))  # (B, D)
        return x * route.flatten(1).amax(-1, keepdim=True)


class FusionBlock(nn.Module):
    """The encoder's self-attention block: the query is pre-normed, keys and values are not
    (encoder.py SelfAttentionBlock), GELU MLP, stochastic depth on both branches."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        d = cfg.dim
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.mlp = gelu_mlp(d, d * cfg.mlp_ratio, d, cfg.dropout)
        self.drop = DropPath(cfg.drop_path)

    def forward(self, x: Tensor, padding: Tensor) -> Tensor:  # (B, N, D), (B, N) True = padded
        x = x + self.drop(self.attn(self.norm1(x), x, x, key_padding_mask=padding, need_weights=False)[0])
        return x + self.drop(self.mlp(self.norm2(x)))


class TimestepEmbedder(nn.Module):
    """t (B,) -> (B, D): cos/sin of t at ``TIME_FREQUENCIES`` / 2 geometric frequencies (max period
    10,000), then Linear, SiLU, Linear (dit.py, after DiT/GLIDE)."""

    freqs: Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(TIME_FREQUENCIES, dim), nn.SiLU(), nn.Linear(dim, dim))
        half = TIME_FREQUENCIES // 2
        self.register_buffer("freqs", torch.exp(-math.log(10_000.0) * torch.arange(half) / half), persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        args = t[:, None] * self.freqs.to(t.dtype)
        return self.mlp(torch.cat([args.cos(), args.sin()], dim=-1))


def _modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1.0 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiTBlock(nn.Module):
    """One DiT block on the agent tokens (B, P, D) with condition y (B, D): adaLN-Zero-modulated
    self-attention and MLP (gated residuals), then cross-attention to the context and a second
    MLP. The last two replace x instead of adding to it, as in the public code's dit.py."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        d, h, p = cfg.dim, cfg.heads, cfg.dropout
        self.norm1, self.norm2, self.norm3, self.norm4 = (nn.LayerNorm(d) for _ in range(4))
        self.attn = nn.MultiheadAttention(d, h, dropout=p, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, h, dropout=p, batch_first=True)
        self.mlp1 = gelu_mlp(d, d * cfg.mlp_ratio, d, tanh=True)
        self.mlp2 = gelu_mlp(d, d * cfg.mlp_ratio, d, tanh=True)
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))

    def forward(self, x: Tensor, y: Tensor, padding: Tensor, context: Tensor, context_padding: Tensor) -> Tensor:
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = self.adaln(y).chunk(6, dim=-1)
        h = _modulate(self.norm1(x), shift_a, scale_a)
        x = x + gate_a.unsqueeze(1) * self.attn(h, h, h, key_padding_mask=padding, need_weights=False)[0]
        x = x + gate_m.unsqueeze(1) * self.mlp1(_modulate(self.norm2(x), shift_m, scale_m))
        x = self.cross_attn(self.norm3(x), context, context, key_padding_mask=context_padding, need_weights=False)[0]
        out: Tensor = self.mlp2(self.norm4(x))
        return out


class DiT(nn.Module):
    """x_t (B, P, K, 4), t (B,) -> x̂_0 (B, P, K, 4), conditioned on the route and the scene."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        d, out = cfg.dim, (1 + cfg.features.future_steps) * 4
        self.preproj = gelu_mlp(out, Widths.for_dim(d).preproj, d)
        self.agent_emb = nn.Embedding(2, d)  # ego, neighbour
        self.time_emb = TimestepEmbedder(d)
        self.blocks = nn.ModuleList(DiTBlock(cfg) for _ in range(cfg.decoder_layers))
        self.final_norm = nn.LayerNorm(d)
        self.final_adaln = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.final_proj = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 4 * d), nn.GELU(approximate="tanh"),
                                        nn.LayerNorm(4 * d), nn.Linear(4 * d, out))

    def forward(self, x: Tensor, t: Tensor, route: Tensor, exists: Tensor, scene: SceneEncoding) -> Tensor:
        b, p, k, _ = x.shape
        kinds = torch.ones(p, dtype=torch.long, device=x.device)
        kinds[0] = 0
        h = self.preproj(x.reshape(b, p, k * 4)) + self.agent_emb(kinds)  # (B, P, D)
        y = route + self.time_emb(t)
        context, context_padding = scene.tokens[:, 1:], ~scene.mask[:, 1:]
        for block in self.blocks:
            h = block(h, y, ~exists, context, context_padding)
        shift, scale = self.final_adaln(y).chunk(2, dim=-1)
        out: Tensor = self.final_proj(_modulate(self.final_norm(h), shift, scale))
        return out.reshape(b, p, k, 4)


# ----------------------------------------------------------------------------- the output
@dataclass(frozen=True, eq=False, kw_only=True)
class DiffusionOutput(PlannerOutput):
    """A ``PlannerOutput`` (one mode: trajectories (B, 1, 1, T, 4), the plan as ``best`` and
    ``ref_free``) plus what the denoising loss reads, in the normalised state space: ``denoised``
    (B, P, T, 4) the network's x̂_0 (in training at a random diffusion time, in evaluation the
    sampler's result), ``target`` (B, P, T, 4) the clean futures and ``target_valid`` (B, P, T)."""

    denoised: Tensor
    target: Tensor
    target_valid: Tensor


def plan_from_states(ego: Tensor, dt: float = DT) -> Tensor:
    """The ego's denoised states (B, T, 4), normalised -> (B, T, 4) x, y, θ, v; v is the distance
    from the previous position (the current one: the origin) over ``dt``, as nuPlan's
    transform_predictions_to_states derives velocities from the positions."""
    xy, heading = denormalise_state(ego)
    return torch.cat([xy, heading.unsqueeze(-1), speeds_from_positions(xy, dt).unsqueeze(-1)], dim=-1)


def agent_predictions(denoised: Tensor, exists: Tensor, batch: PlanningBatch) -> Tensor:
    """(B, A, T, 3) x, y, θ per agent: the denoised futures of the neighbours present now; every
    other agent (not denoised, or not observed now) holds its latest pose."""
    pose = agent_pose(batch.agent_history, batch.agent_valid)  # (B, A, 3)
    held = pose.unsqueeze(2).expand(-1, -1, denoised.shape[2], -1)
    n = denoised.shape[1] - 1
    xy, heading = denormalise_state(denoised[:, 1:])
    mine = torch.cat([xy, heading.unsqueeze(-1)], dim=-1)
    mine = torch.where(exists[:, 1:, None, None], mine, held[:, :n])
    return torch.cat([mine, held[:, n:]], dim=1)


# ----------------------------------------------------------------------------- the model
class DiffusionPlanner(nn.Module):
    """The whole network; ``encode`` and ``decode`` have ``PlannerModel``'s contracts."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.agent_encoder = AgentMixerEncoder(cfg)
        self.lane_encoder = LaneMixerEncoder(cfg)
        self.pos_emb = nn.Linear(4 + POS_TYPES, cfg.dim)
        self.fusion = nn.ModuleList(FusionBlock(cfg) for _ in range(cfg.encoder_layers))
        self.fusion_norm = nn.LayerNorm(cfg.dim)
        self.route_encoder = RouteEncoder(cfg)
        self.dit = DiT(cfg)
        self.apply(_init_weights)
        self._init_special()

    def _init_special(self) -> None:
        """diffusion_planner.py initialize_weights: N(0, 0.02) position, type, speed and light
        embeddings and time MLP; zero adaLN modulations and a zero output layer (adaLN-Zero)."""
        small: list[nn.Module] = [self.pos_emb, self.agent_encoder.type_emb, self.lane_encoder.speed_emb,
                                  self.lane_encoder.light_emb, self.dit.time_emb.mlp[0], self.dit.time_emb.mlp[2]]
        zeroed: list[nn.Module] = [self.dit.final_adaln[-1], self.dit.final_proj[-1]]
        for block in self.dit.blocks:
            assert isinstance(block, DiTBlock)
            zeroed.append(block.adaln[-1])
        for lin in small:
            assert isinstance(lin, nn.Linear)
            nn.init.normal_(lin.weight, std=0.02)
        for lin in zeroed:
            assert isinstance(lin, nn.Linear)
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def encode(self, batch: PlanningBatch) -> SceneEncoding:
        """Tokens (B, 1 + A + L, D) ordered [ego, agents, lanes]; the ego token is the route
        encoding (the DiT's condition; the ego's own state is not encoded, as in the public code).
        The first agent token is never padding (encoder.py FusionEncoder: mask[:, 0] = False), so a
        scene without agents or lanes still has a key. ``batch`` must be sanitised."""
        agents, a_pos = self.agent_encoder(batch)
        lanes, l_pos = self.lane_encoder(batch)
        real = torch.cat([batch.agent_valid.any(-1), batch.lane_valid], dim=1)  # (B, A + L)
        real[:, 0] = True
        x = torch.cat([agents, lanes], dim=1) + self.pos_emb(torch.cat([a_pos, l_pos], dim=1)) * real.unsqueeze(-1)
        for block in self.fusion:
            x = block(x, ~real)
        route = self.route_encoder(batch).unsqueeze(1)
        tokens = torch.cat([route, self.fusion_norm(x)], dim=1)
        mask = torch.cat([torch.ones_like(real[:, :1]), real], dim=1)
        return SceneEncoding(tokens=tokens, mask=mask, num_agents=batch.agent_history.shape[1])

    def decode(self, batch: PlanningBatch, scene: SceneEncoding) -> DiffusionOutput:
        """Training: x̂_0 of the noised clean futures at t ~ U(T_MIN, 1); evaluation: DPM-Solver++
        from the seeded x_T. Both give the plan from the ego's x̂_0 (``plan_from_states``)."""
        current, exists = current_states(batch, self.cfg.diffusion_neighbors)  # (B, P, 4), (B, P)
        target, target_valid = clean_futures(batch, self.cfg.diffusion_neighbors)  # (B, P, T, 4), (B, P, T)

        def denoise(x: Tensor, t: Tensor) -> Tensor:
            return self.dit(x, t, scene.ego, exists, scene)

        def impose_current(x: Tensor) -> Tensor:
            return torch.cat([current.unsqueeze(2), x[:, :, 1:]], dim=2)

        if self.training:
            b = target.shape[0]
            t = torch.rand(b, dtype=target.dtype, device=target.device) * (1.0 - T_MIN) + T_MIN
            x0 = denoise(torch.cat([current.unsqueeze(2), diffuse(target, t, torch.randn_like(target))], dim=2), t)
        else:
            gen = torch.Generator(device=target.device).manual_seed(self.cfg.diffusion_seed)
            noise = torch.randn(target.shape, generator=gen, dtype=target.dtype, device=target.device) * PRIOR_STD
            x0 = dpm_solver_pp(denoise, torch.cat([current.unsqueeze(2), noise], dim=2), self.cfg.diffusion_steps,
                               impose_current)
        denoised = x0[:, :, 1:]
        plan = plan_from_states(denoised[:, 0])
        b = plan.shape[0]
        return DiffusionOutput(trajectories=plan[:, None, None], scores=plan.new_zeros(b, 1, 1), ref_free=plan,
                               prediction=agent_predictions(denoised, exists, batch), best=plan,
                               best_index=torch.zeros(b, dtype=torch.long, device=plan.device),
                               scene_tokens=scene.tokens, scene_mask=scene.mask, target_rule="winner",
                               denoised=denoised, target=target, target_valid=target_valid)


def _init_weights(module: nn.Module) -> None:
    """diffusion_planner.py _basic_init: xavier-uniform linear weights, zero biases, unit LayerNorms,
    N(0, 0.02) embeddings."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, std=0.02)
