"""Model selection by closed-loop score: the checkpoint kept is the one that drives best.

The validation loss of an imitation planner says little about how it drives: a model can lower
its ADE while it learns to leave the road a second after the start. So every ``select_every``
epochs the model being trained drives a small fixed set of validation scenarios (recordings the
training split never saw; non-reactive, nuPlan's metrics), the mean score x 100 is logged as
``val/closed_loop`` beside the validation losses (``val/cls`` is the mode-classification loss).

Which weights are kept is a paired test, not the highest mean: the newest weights replace the kept
ones unless the kept ones drove significantly better on the same scenarios (the 95 % paired
bootstrap interval of new − kept lies below 0, :func:`keeps_newer`). On a dozen scenarios one
scenario is ~8 points, so "best mean so far" picks noise (on benchmark v2 it kept epoch 1 of 5,
whose weights then drove 8.6 points worse on 132 held-out scenarios, docs/results.md); later
weights of a decaying learning-rate schedule are the better prior, and an earlier checkpoint is
kept only on evidence. The kept weights are written to ``RUN/best.safetensors``; at the end of
training ``train`` makes them the run's ``model.safetensors`` (the last weights stay in
``last.safetensors``).

The callback's state (best score, its step, the history) travels in every training checkpoint,
so a resumed run keeps the selection it had.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback

from diffplan.evaluation.stats import paired_difference
from diffplan.model.planner_model import PlannerModel
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import SimConfig

BEST_FILE = "best.safetensors"
SELECTION_METRIC = "val/closed_loop"  #: the logged closed-loop score (CLS x 100)
LAST_FILE = "last.safetensors"
#: fewer scenarios than this cannot make a paired difference significant here (the percentile
#: bootstrap of a handful of values is far too narrow): the newest weights are then always kept
MIN_PAIRED_SCENARIOS = 10


@dataclass(frozen=True)
class SelectionPoint:
    """One closed-loop validation: when, the mean score x 100, its wall time and the per-scenario
    scores in [0, 1] (in the selection's scenario order; empty in a pre-paired-rule checkpoint)."""

    epoch: int
    step: int
    score: float
    num_scenarios: int
    seconds: float
    scores: tuple[float, ...] = ()


def keeps_newer(kept: SelectionPoint, new: SelectionPoint) -> bool:
    """The newer weights replace the kept ones unless the kept ones drove significantly better on
    the same scenarios: the 95 % paired bootstrap interval of new − kept lies entirely below 0,
    on at least ``MIN_PAIRED_SCENARIOS`` scenarios. Without per-scenario scores (an old
    checkpoint's point) the higher mean decides."""
    if not kept.scores or len(kept.scores) != len(new.scores):
        return new.score > kept.score
    if len(new.scores) < MIN_PAIRED_SCENARIOS:
        return True
    ids = [str(i) for i in range(len(new.scores))]
    cmp = paired_difference(dict(zip(ids, kept.scores)), dict(zip(ids, new.scores)))
    return not (cmp.significant and cmp.difference.mean < 0.0)


class ClosedLoopSelection(Callback):
    """Drives ``scenarios`` with the current weights every ``every_epochs`` epochs (and after the
    last one) and keeps the weights :func:`keeps_newer` chooses in ``run_dir / BEST_FILE``."""

    def __init__(self, scenarios: Sequence[Scenario], run_dir: Path, every_epochs: int = 1,
                 mode: str = "nonreactive", log: Callable[[str], None] | None = None) -> None:
        self.scenarios = list(scenarios)
        self.run_dir = Path(run_dir)
        self.every_epochs = max(1, every_epochs)
        self.sim = SimConfig(mode=mode)  # type: ignore[arg-type]
        self.say = log or print
        self.history: list[SelectionPoint] = []
        self.best: SelectionPoint | None = None

    def score(self, model: PlannerModel) -> list[float]:
        """Closed-loop scores in [0, 1] of a copy of ``model`` (eval mode), one per scenario."""
        from diffplan.evaluation.runner import evaluate_planner
        from diffplan.planning.learned import LearnedPlanner

        clone = copy.deepcopy(model).to("cpu").eval()
        threads = torch.get_num_threads()
        scores = []
        try:
            for scenario in self.scenarios:
                # 0: keep the training process's threads; the headings of the model config (plan_heading)
                planner = LearnedPlanner(clone, threads=0)
                try:
                    scores.append(evaluate_planner(scenario, planner, self.sim)[0].score)
                finally:
                    planner.close()
        finally:
            torch.set_num_threads(threads)
        return scores

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        epoch = trainer.current_epoch + 1  # epochs done
        last = trainer.max_epochs is not None and epoch >= trainer.max_epochs
        if not self.scenarios or (epoch % self.every_epochs and not last):
            return
        if not trainer.is_global_zero:
            return
        from diffplan.training.checkpoint import save_weights

        t0 = time.perf_counter()
        model = pl_module.model
        assert isinstance(model, PlannerModel)
        scores = self.score(model)
        value = 100.0 * sum(scores) / max(1, len(scores))
        point = SelectionPoint(epoch, trainer.global_step, value, len(self.scenarios), time.perf_counter() - t0,
                               tuple(scores))
        self.history.append(point)
        pl_module.log(SELECTION_METRIC, value, rank_zero_only=True)
        better = self.best is None or keeps_newer(self.best, point)
        if better:
            self.best = point
            save_weights(self.run_dir / BEST_FILE, model.state_dict(), model.cfg)
        best = self.best
        assert best is not None
        self.say(f"closed-loop validation, epoch {epoch} (step {point.step}): {value:.2f} on "
                 f"{point.num_scenarios} scenarios in {point.seconds:.0f} s"
                 + (" (kept)" if better else f" (significantly worse than step {best.step}'s "
                                             f"{best.score:.2f}: those weights stay)"))

    def summary(self) -> dict[str, Any] | None:
        """What was selected and the history, for the run's config.json (None if never run)."""
        if self.best is None:
            return None
        return {"by": SELECTION_METRIC, "rule": "newest unless significantly worse (paired bootstrap, 95 %)",
                "mode": str(self.sim.mode), "num_scenarios": len(self.scenarios),
                "scenario_ids": [s.id for s in self.scenarios], "best": asdict(self.best),
                "history": [asdict(p) for p in self.history]}

    def state_dict(self) -> dict[str, Any]:
        return {"history": [asdict(p) for p in self.history], "best": asdict(self.best) if self.best else None}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        def point(p: dict[str, Any]) -> SelectionPoint:
            return SelectionPoint(**{**p, "scores": tuple(p.get("scores", ()))})

        self.history = [point(p) for p in state_dict.get("history", [])]
        best = state_dict.get("best")
        self.best = point(best) if best else None


def selection_scenarios(data_dir: Path, count: int) -> list[Scenario]:
    """``count`` closed-loop scenarios of the cache's validation recordings, spread over sources
    and types (a fixed subset: sorted ids, then round robin)."""
    from diffplan.evaluation.scenarios import spread, validation_scenarios

    return spread(validation_scenarios([], data_dir), count)
