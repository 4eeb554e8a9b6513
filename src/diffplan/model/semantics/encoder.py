"""Φ (Eq. 3) and the semantic feature: prompt + instructions + scene tokens -> LLM -> f_sem -> F_sem.

Which scene encoder feeds the LLM: a separate instance of the planner's encoder
(``SceneTokenEncoder``: ``PlannerModel.encode`` with the decoder and heads removed), as AsyncDriver
feeds its LLM from a separate GameFormer encoder. It trains with the LLM in alignment (stage 1)
and is frozen with it afterwards, so F_sem can be cached per sample while the planner's own
encoder keeps training in stage 2 (the LLM's input never drifts under it). The LLM's scene
encoder builds on the same ``FeatureConfig`` as the planner, so one feature build per step serves
both.

Sequence layout per sample (AsyncDriver: the projected scene right after ``<map>``)::

    <bos> system prompt ... Scene: <map> [scene tokens] </map> Route guidance: {instructions} Summary: <eos>

or, for a tokenizer with a chat template (a pretrained instruct model, ``PromptTokenizer.frame``),
the same text as a system and a user message followed by the assistant turn's header, f_sem then
being the state of that header's last token.

Text tokens are embedded by the LLM's embedding table; the scene tokens (B, N, D_scene) go through a
bias-free Linear to the LLM width. Padded scene tokens (mask False) are dropped, not masked: every
sample's sequence is packed (prefix, its real scene tokens, its suffix), right-padded to the batch's
longest, with positions 0..L_b-1. That is exactly what masking them with positions counted over
the real tokens would compute, and shorter. f_sem is the hidden state of each sample's last real
token (the ``<eos>``, Eqs. 4-5), F_sem = Linear(f_sem) ∈ R^128 (Eq. 6).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from diffplan.features.batch import FeatureConfig, PlanningBatch
from diffplan.model.config import PlannerModelConfig, preset
from diffplan.model.planner_model import PlannerModel, SceneEncoding, sanitize_batch
from diffplan.model.semantics import prompt as nav
from diffplan.model.semantics.llm import backbone, hidden_size, llm_dtype
from diffplan.model.semantics.prompt import PromptConfig
from diffplan.model.semantics.tokenizer import PromptTokenizer

FEATURE_DIM = 128  #: D_p, the width of F_sem
_SUFFIX_CACHE = 4096  # distinct instruction suffixes kept tokenised


def scene_config(features: FeatureConfig = FeatureConfig()) -> PlannerModelConfig:
    """The LLM's scene encoder: the planner's ``tiny`` encoder on the given features, the ego's
    kinematic state always visible (the alignment heads read speed and acceleration)."""
    return replace(preset("tiny"), ego_state_dropout=0.0, semantic_dim=0, features=features)


class SceneTokenEncoder(nn.Module):
    """``PlannerModel``'s encoder alone: PlanningBatch -> scene tokens (B, N, D) and mask (B, N)."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        model = PlannerModel(cfg)
        del model.decoder, model.prediction_head, model.ref_free_head  # unused: only encode() runs
        self.model = model
        self.cfg = cfg

    def forward(self, batch: PlanningBatch) -> SceneEncoding:
        return self.model.encode(sanitize_batch(batch))


@dataclass(frozen=True, eq=False)
class LLMInput:
    """Φ's output. embeds (B, L, D_llm); mask (B, L) True = real; positions (B, L); last (B,) index
    of the last real token; scene_start: index of the first scene token (right after ``<map>``);
    scene_count (B,) real scene tokens per sample."""

    embeds: Tensor
    mask: Tensor
    positions: Tensor
    last: Tensor
    scene_start: int
    scene_count: Tensor


@dataclass(frozen=True, eq=False)
class SemanticOutput:
    """f_sem (B, D_llm) float32, the last real token's hidden state; feature (B, 128) F_sem."""

    f_sem: Tensor
    feature: Tensor


def training_instructions(batch: PlanningBatch) -> list[str]:
    """Instructions from each sample's expert future (stage 1 and the feature cache)."""
    fut, valid = batch.ego_future.cpu().numpy(), batch.ego_future_valid.cpu().numpy()
    return [nav.instruction_text(nav.from_future(fut[b], valid[b])) for b in range(len(fut))]


def reference_instructions(batch: PlanningBatch, length_m: float = nav.REFERENCE_LENGTH_M) -> list[str]:
    """Instructions from each sample's first real reference line (the subject's own lane first)."""
    return [nav.instruction_text(items) for items in reference_maneuvers(batch, length_m)]


def reference_maneuvers(batch: PlanningBatch, length_m: float = nav.REFERENCE_LENGTH_M) -> list[list[nav.Maneuver]]:
    pts, hd = batch.ref_points.cpu().numpy(), batch.ref_heading.cpu().numpy()
    pvalid, lvalid = batch.ref_point_valid.cpu().numpy(), batch.ref_valid.cpu().numpy()
    return [nav.from_reference_lines(pts[b], hd[b], pvalid[b], lvalid[b], length_m) for b in range(len(pts))]


class SemanticEncoder(nn.Module):
    """scene encoder + scene projection + LLM + feature adapter (Eqs. 3-6)."""

    def __init__(self, llm: nn.Module, tokenizer: PromptTokenizer, scene_cfg: PlannerModelConfig,
                 prompt: PromptConfig = PromptConfig(), feature_dim: int = FEATURE_DIM) -> None:
        super().__init__()
        self.llm = llm
        self.tokenizer = tokenizer
        self.prompt = prompt
        self.scene = SceneTokenEncoder(scene_cfg)
        width = hidden_size(llm)
        self.scene_proj = nn.Linear(scene_cfg.dim, width, bias=False)  # AsyncDriver's map_adapter
        self.adapter = nn.Linear(width, feature_dim)  # Eq. 6
        self.feature_dim = feature_dim
        self.frame = tokenizer.frame(prompt)
        prefix = [tokenizer.bos_id] * self.frame.bos + tokenizer.encode(self.frame.prefix)
        if prefix[-1] != tokenizer.map_open_id:
            raise ValueError("the prompt prefix does not end with the <map> token")
        self.prefix_ids = prefix
        self._suffixes: OrderedDict[str, list[int]] = OrderedDict()

    @property
    def features_config(self) -> FeatureConfig:
        return self.scene.cfg.features

    def _suffix_ids(self, instruction: str) -> list[int]:
        ids = self._suffixes.get(instruction)
        if ids is None:
            ids = self.tokenizer.encode(self.frame.suffix_text(instruction)) + [self.tokenizer.eos_id] * self.frame.eos
            self._suffixes[instruction] = ids
            if len(self._suffixes) > _SUFFIX_CACHE:
                self._suffixes.popitem(last=False)
        return ids

    def build_inputs(self, scene: SceneEncoding, instructions: list[str]) -> LLMInput:
        """Φ: pack [prefix | real scene tokens | suffix] per sample and right-pad (see module doc)."""
        tokens, smask = scene.tokens, scene.mask
        b = tokens.shape[0]
        if len(instructions) != b:
            raise ValueError(f"{len(instructions)} instructions for a batch of {b}")
        embed = backbone(self.llm).get_input_embeddings()
        dtype = llm_dtype(self.llm)
        device = tokens.device
        prefix = torch.tensor(self.prefix_ids, dtype=torch.long, device=device)
        suffixes = [self._suffix_ids(s) for s in instructions]
        m = max(len(s) for s in suffixes)
        suffix_ids = torch.full((b, m), self.tokenizer.pad_id, dtype=torch.long, device=device)
        suffix_mask = torch.zeros(b, m, dtype=torch.bool, device=device)
        for i, ids in enumerate(suffixes):
            suffix_ids[i, :len(ids)] = torch.tensor(ids, dtype=torch.long, device=device)
            suffix_mask[i, :len(ids)] = True
        p = len(prefix)
        full = torch.cat([embed(prefix).unsqueeze(0).expand(b, p, -1), self.scene_proj(tokens).to(dtype),
                          embed(suffix_ids)], dim=1)  # (B, P + N + M, D_llm)
        keep = torch.cat([torch.ones(b, p, dtype=torch.bool, device=device), smask, suffix_mask], dim=1)
        # real entries first, each sample's order kept: a stable sort on "is padding"
        order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)
        length = keep.sum(1)  # (B,)
        top = int(length.max())
        order = order[:, :top]
        embeds = full.gather(1, order.unsqueeze(-1).expand(-1, -1, full.shape[-1]))
        steps = torch.arange(top, device=device)
        mask = steps.unsqueeze(0) < length.unsqueeze(1)
        return LLMInput(embeds=embeds, mask=mask, positions=steps.unsqueeze(0).expand(b, top), last=length - 1,
                        scene_start=p, scene_count=smask.sum(1))

    def run_llm(self, inputs: LLMInput) -> Tensor:
        """f_sem (B, D_llm) float32: the last real token's hidden state after the final norm."""
        out = backbone(self.llm)(inputs_embeds=inputs.embeds, attention_mask=inputs.mask.long(),
                                 position_ids=inputs.positions, use_cache=False)
        hidden = out.last_hidden_state  # (B, L, D_llm)
        return hidden[torch.arange(hidden.shape[0], device=hidden.device), inputs.last].float()

    def forward(self, batch: PlanningBatch, instructions: list[str]) -> SemanticOutput:
        inputs = self.build_inputs(self.scene(batch), instructions)
        f_sem = self.run_llm(inputs)
        return SemanticOutput(f_sem=f_sem, feature=self.adapter(f_sem))

    def features(self, batch: PlanningBatch, instructions: list[str]) -> Tensor:
        """F_sem (B, 128) in inference mode (what the cache and the closed loop use)."""
        with torch.inference_mode():
            return self(batch, instructions).feature.float()

    def freeze(self) -> SemanticEncoder:
        """Stage 2: everything fixed (eval mode, no gradients)."""
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        return self
