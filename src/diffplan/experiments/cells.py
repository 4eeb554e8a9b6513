"""Experiment cells: one table row at one seed, with everything needed to compute it.

A ``Cell`` is a dataset option set (``DataOptions``), an optional LLM stage (``LLMOptions``),
training overrides for the planner preset, the evaluation planner with its options, and the
closed-loop modes. Rule-based rows have no dataset and no seed (they are deterministic). The
labels (``table``, ``variant``) are not part of ``Cell.spec(mode)``: two tables that hold the same
computation (M2 and R0, M3 and the adaptive schedule, M1 and r = 50 m) share one result per mode.
The scheduler's "interaction factor" of the paper is our ``conflicts`` factor (Eq. 7's N̄_conf).

The paper's six tables (``TABLES``, beside our generalisation table) follow the paper's layout,
row order and labels; ``Row.paper`` holds the paper's own numbers (nuPlan Hard20) for the side
column. The paper's ablations are reactive (CLS-R: its M3 row equals the reactive table's 78.29),
so they run in reactive mode here too.

The baselines table's learned rows are recipes of our stack (``BASELINE_RECIPES``; facts and file
references in docs/baselines.md): PlanTF (``architecture`` plantf), PLUTO with and without its
post-processing (our M0 with and without ``post=pdm``), AsyncDriver-style (M3 without the
refinement, with a fixed-interval LLM schedule), Diffusion Planner (``architecture`` diffusion),
UrbanDriver (``architecture`` urbandriver, trained closed loop through its unroll) and ours (M3).
Rows we do not have are ``absent``: they keep their paper numbers and their reason, and get no cell.

The generalisation table is ours (no anchor reports one): M1 trained on one source group only
(``scenario.sources.SOURCE_GROUPS``; ``train_sources``) and tested on the whole test split, whose
scores the table breaks down by the group each test scenario comes from; M1 on every source and
PDM-Closed are its reference rows.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from diffplan.errors import DiffplanError

MODES = ("nonreactive", "reactive")
NR, R = ("nonreactive",), ("reactive",)

@dataclass(frozen=True)
class DataOptions:
    """Options of ``build_dataset``: augmentation mode, screening radius (m), the random selection
    mode's seed and the steps between sample times."""

    augment: str = "none"
    radius: float = 50.0
    seed: int = 0
    sample_every: int = 10


@dataclass(frozen=True)
class LLMOptions:
    """Stage 1 (alignment) of the LLM branch: ``train_alignment`` preset and settings."""

    preset: str = "small"
    epochs: int = 3
    batch_size: int = 16
    max_steps: int = -1
    seed: int = 0
    pretrained: str | None = None  # a registered pretrained LLM (LoRA) instead of ``preset``
    val_samples: int = -1  # val samples scored per epoch (-1: all)


@dataclass(frozen=True)
class Profile:
    """The compute budget of a run: planner preset and training settings, LLM stage, test size.

    ``max_scenarios`` 0 = every scenario of the hard split; ``per_type`` is the hard split's N;
    ``sim_steps`` the simulated steps per scenario (150 = nuPlan's 15 s; fewer only for smoke runs).
    ``steps`` > 0 trains every row for exactly that many optimizer steps, however large its data
    (as many epochs as that takes, the warm-up the same fraction of the run as ``train``'s): equal
    budgets where rows train on data of different sizes, as the generalisation table's groups do.
    0 trains ``train``'s epochs (a smaller group then trains fewer steps)."""

    name: str
    preset: str = "tiny"
    train: tuple[tuple[str, Any], ...] = (("epochs", 10), ("batch_size", 32), ("warmup_epochs", 1.0))
    llm: LLMOptions = field(default_factory=LLMOptions)
    #: the stage-1 budget of a pretrained LLM's rows (LoRA steps of a 135M model, not epochs)
    pretrained_llm: LLMOptions = field(default_factory=lambda: LLMOptions(epochs=1, max_steps=300, val_samples=256))
    sample_every: int = 10
    max_scenarios: int = 0
    per_type: int = 20
    sim_steps: int = 150
    steps: int = 0

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise DiffplanError(f"steps {self.steps}: 0 (the profile's epochs) or more")

    def training(self) -> dict[str, Any]:
        """The training settings of a row: ``train``, with ``steps`` as its budget when set."""
        train: dict[str, Any] = dict(self.train)
        if self.steps:
            # max_steps ends the run; ``steps`` epochs of at least one batch each are never fewer
            fraction = train["warmup_epochs"] / train["epochs"]
            train.update(epochs=self.steps, max_steps=self.steps, warmup_epochs=fraction * self.steps)
        return train


FULL = Profile("full")
QUICK = Profile("quick", train=(("epochs", 1), ("batch_size", 32), ("warmup_epochs", 0.0)),
                llm=LLMOptions(epochs=1, batch_size=16, max_steps=4),
                pretrained_llm=LLMOptions(epochs=1, batch_size=4, max_steps=2, val_samples=8), max_scenarios=2,
                sim_steps=60)

#: the real pretrained LLM's rows (components, schedules) carry this suffix
SMOLLM2 = " (SmolLM2)"


def _smollm2_absent() -> str:
    """Why the SmolLM2 rows cannot run here ('' when they can)."""
    from diffplan.model.semantics.pretrained import REGISTRY, available

    entry = REGISTRY["smollm2"]
    return "" if available(entry) else f"needs the {entry.distribution} package: {entry.install_hint}"


_SMOLLM2_ABSENT = _smollm2_absent()  # looked up once: six rows share it


@dataclass(frozen=True)
class Cell:
    table: str
    variant: str
    seed: int | None  # None: nothing trained, the cell is deterministic
    planner: str  # a name of diffplan.evaluation.planners.PLANNERS
    modes: tuple[str, ...]
    data: DataOptions | None = None  # None: no training
    llm: LLMOptions | None = None  # None: no semantic branch
    preset: str = "tiny"
    train: tuple[tuple[str, Any], ...] = ()  # planner training overrides (without the seed)
    options: tuple[tuple[str, str], ...] = ()  # evaluation planner options (the LLM run is added at run time)

    def __post_init__(self) -> None:
        if not self.modes or any(m not in MODES for m in self.modes):
            raise DiffplanError(f"cell {self.table}/{self.variant}: modes {self.modes} must be among {MODES}")
        if (self.data is None) != (self.seed is None):
            raise DiffplanError(f"cell {self.table}/{self.variant}: a trained cell has a seed, a rule-based one none")
        if self.llm is not None and self.data is None:
            raise DiffplanError(f"cell {self.table}/{self.variant}: the LLM stage needs a dataset")

    @property
    def trained(self) -> bool:
        return self.data is not None

    def training_overrides(self) -> dict[str, Any]:
        """The planner's training overrides, seed included."""
        return {**dict(self.train), "seed": self.seed}

    def model_spec(self) -> dict[str, Any] | None:
        """What determines the trained model (None for rule-based cells)."""
        if self.data is None:
            return None
        return {"data": asdict(self.data), "llm": asdict(self.llm) if self.llm else None, "preset": self.preset,
                "train": dict(sorted(self.training_overrides().items()))}

    def spec(self, mode: str) -> dict[str, Any]:
        """The full computation of this cell in one closed-loop mode, labels excluded (JSON-able)."""
        if mode not in self.modes:
            raise DiffplanError(f"cell {self.table}/{self.variant} does not run in {mode} mode")
        return {"planner": self.planner, "mode": mode, "model": self.model_spec(),
                "options": dict(sorted(self.options))}


@dataclass(frozen=True)
class Row:
    """A row of a table in the paper's layout; ``paper`` maps mode -> (score, runtime ms or None);
    ``absent`` says why we have no planner for the row (then it has no cell)."""

    variant: str
    label: str
    paper: dict[str, tuple[float, float | None]] = field(default_factory=dict)
    absent: str = ""


@dataclass(frozen=True)
class TableDef:
    name: str
    title: str
    modes: tuple[str, ...]
    columns: str  # "metrics" (score + metric columns), "runtime" (score + ms per step), "score"
    rows: tuple[Row, ...]
    label_header: str = "Description"
    #: the claims the table tests: (B, A) row variants, each reported as the paired difference B − A
    comparisons: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        variants = {r.variant for r in self.rows}
        for pair in self.comparisons:
            if not set(pair) <= variants or pair[0] == pair[1]:
                raise ValueError(f"table {self.name}: comparison {pair} must name two different rows of "
                                 f"{sorted(variants)}")


def _p(nr: float | None = None, r: float | None = None, ms: float | None = None) -> dict[str, tuple[float,
                                                                                                    float | None]]:
    out: dict[str, tuple[float, float | None]] = {}
    if nr is not None:
        out["nonreactive"] = (nr, ms)
    if r is not None:
        out["reactive"] = (r, ms)
    return out


TABLES: dict[str, TableDef] = {t.name: t for t in (
    TableDef("baselines", "Closed-loop baselines (paper Tables: non-reactive and reactive challenges)", MODES,
             "metrics", (
                 Row("Log replay", "the expert (reference; not in the paper)"),
                 Row("IDM", "rule-based", _p(56.16, 62.26)),
                 Row("GC-PGP", "goal-conditioned PGP", _p(47.02, 44.29),
                     absent="not built: PGP's policy samples traversals of a lane graph, which our features do "
                            "not hold (docs/baselines.md)"),
                 Row("UrbanDriver", "vectorised policy trained closed loop", _p(51.67, 49.06)),
                 Row("PDM-Closed", "rule-based", _p(64.18, 62.26)),
                 Row("PlanTF", "Transformer encoder, one planning head on the ego token, state dropout",
                     _p(72.56, 60.34)),
                 Row("PLUTO w/o refine", "our M0, the PLUTO-style IL planner (paper: PLUTO w/o refine.*)",
                     _p(74.26, 60.91)),
                 Row("AsyncDriver", "M3 without the refinement, LLM every 3 steps (fixed)", _p(74.27, 64.89)),
                 Row("Diffusion Planner", "DiT denoising ego and neighbour futures jointly, DPM-Solver++",
                     _p(75.47, 68.50)),
                 Row("PLUTO", "our M0 + PLUTO's post-processing (post=pdm)", _p(80.82, 76.88)),
                 Row("Ours", "our M3", _p(83.63, 78.29)),
             ), label_header="Method",
             comparisons=(*(("Ours", v) for v in ("PDM-Closed", "PLUTO", "Diffusion Planner", "AsyncDriver",
                                                  "PLUTO w/o refine", "PlanTF", "UrbanDriver", "IDM")),
                          ("PLUTO", "PLUTO w/o refine"), ("PDM-Closed", "IDM"))),
    # the paper reports this ablation in CLS-R; the NR half is ours (each component in both modes)
    TableDef("components", "Ablation: components (paper: effects of each component, CLS-R)", MODES, "metrics", (
        Row("M0", "IL Planner", _p(r=60.43)),
        Row("M1", "M0 + Data Aug.", _p(r=65.60)),
        # ours, not in the paper: M1's models with the refinement at inference only
        Row("M1+Opt", "M1 + Diff. Opt. at inference only (not trained through it)"),
        Row("M2", "M1 + Diff. Opt.", _p(r=75.19)),
        Row("M3*", "M2 + AsyncLLM w/o adaptive gate", _p(r=76.45)),
        Row("M3", "M2 + AsyncLLM (Ours)", _p(r=78.29)),
        # ours, not in the paper: the paper's pretrained LLaMA + LoRA in place of the randomly initialised `small`
        Row("M3" + SMOLLM2, "M3 with pretrained SmolLM2-135M-Instruct + LoRA as the LLM", absent=_SMOLLM2_ABSENT),
    ), label_header="Model", comparisons=(("M1", "M0"), ("M1+Opt", "M1"), ("M2", "M1"), ("M2", "M1+Opt"),
                                          ("M3*", "M2"), ("M3", "M2"), ("M3", "M3*"), ("M3" + SMOLLM2, "M3"))),
    TableDef("residuals", "Ablation: residual categories of the differentiable optimizer (CLS-R)", R, "metrics", (
        Row("R0", "None, full residual set", _p(r=75.19)),
        Row("R1", "Efficiency residuals", _p(r=60.83)),
        Row("R2", "Comfort residuals", _p(r=66.93)),
        Row("R3", "Safety residuals", _p(r=65.69)),
    ), label_header="Removed residual category", comparisons=(("R1", "R0"), ("R2", "R0"), ("R3", "R0"))),
    TableDef("schedules", "Ablation: LLM update schedules (CLS-R, runtime per planning step)", R, "runtime", (
        Row("every-step", "Synchronous LLM, every step", _p(r=80.46, ms=477)),
        Row("fixed-3", "Fixed high frequency LLM, 3 frames", _p(r=79.61, ms=237)),
        Row("fixed-9", "Fixed medium frequency LLM, 9 frames", _p(r=76.74, ms=155)),
        Row("fixed-29", "Fixed low frequency LLM, 29 frames", _p(r=75.33, ms=126)),
        Row("adaptive", "Complexity-aware AsyncLLM, adaptive", _p(r=78.29, ms=172)),
        *(Row(v + SMOLLM2, f"{label}, pretrained SmolLM2-135M-Instruct + LoRA", absent=_SMOLLM2_ABSENT)
          for v, label in (("every-step", "Synchronous LLM"), ("fixed-3", "Fixed LLM, 3 frames"),
                           ("fixed-9", "Fixed LLM, 9 frames"), ("fixed-29", "Fixed LLM, 29 frames"),
                           ("adaptive", "Complexity-aware AsyncLLM"))),
    ), label_header="Model, interval",
        comparisons=(*(("adaptive", v) for v in ("every-step", "fixed-3", "fixed-9", "fixed-29")),
                     *((v + SMOLLM2, v) for v in ("every-step", "fixed-3", "fixed-9", "fixed-29", "adaptive")))),
    TableDef("scheduler", "Ablation: the complexity-aware scheduler (CLS-R, runtime per planning step)", R,
             "runtime", (
                 Row("adaptive", "Default scheduler (0.35, 0.65)", _p(r=78.29, ms=172)),
                 Row("adaptive-low", "Low thresholds (0.25, 0.55)", _p(r=78.83, ms=224)),
                 Row("adaptive-high", "High thresholds (0.45, 0.75)", _p(r=75.63, ms=132)),
                 Row("without-ttc", "w/o TTC factor", _p(r=70.74, ms=146)),
                 Row("without-conflicts", "w/o interaction factor", _p(r=72.57, ms=138)),
                 Row("without-navigation", "w/o navigation change factor", _p(r=75.21, ms=155)),
                 Row("without-variation", "w/o scene variation factor", _p(r=76.46, ms=163)),
             ), label_header="Setting",
             comparisons=tuple((v, "adaptive") for v in ("adaptive-low", "adaptive-high", "without-ttc",
                                                         "without-conflicts", "without-navigation",
                                                         "without-variation"))),
    TableDef("augmentation", "Ablation: surrounding-agent-centric augmentation (M1, CLS-R)", R, "score", (
        Row("random", "Selection rule: random selection", _p(r=61.35)),
        Row("interaction", "Selection rule: interaction-aware selection", _p(r=65.60)),
        Row("r=15", "Screening radius r = 15 m", _p(r=60.89)),
        Row("r=25", "Screening radius r = 25 m", _p(r=62.54)),
        Row("r=50", "Screening radius r = 50 m", _p(r=65.60)),
        Row("r=75", "Screening radius r = 75 m", _p(r=65.83)),
        Row("r=100", "Screening radius r = 100 m", _p(r=66.13)),
    ), label_header="Group: setting",
        comparisons=(("interaction", "random"), *((f"r={r}", "r=50") for r in (15, 25, 75, 100)))),
    # ours, not in the paper: does a planner trained on one kind of traffic drive in another?
    TableDef("generalization", "Cross-dataset generalisation: M1 trained on one source group, tested on each",
             MODES, "groups", (
                 Row("all", "every source (M1)"),
                 Row("urban", "urban intersections: SinD, TAF-BW"),
                 Row("motorway", "motorways: highD, exiD"),
                 Row("ego-logged", "ego-vehicle logs: nuScenes, Waymo, Argoverse 2"),
                 Row("sumo", "SUMO traffic on real city networks"),
                 Row("PDM-Closed", "rule-based reference (nothing trained)"),
             ), label_header="Trained on",
             comparisons=(*((v, "all") for v in ("urban", "motorway", "ego-logged", "sumo")), ("all", "PDM-Closed"))),
)}

#: the screening radii of the augmentation table's sweep, in row order
RADII = (15.0, 25.0, 50.0, 75.0, 100.0)
#: AsyncDriver's fixed LLM interval: its code's ``llm_inf_step`` (default 1, a CLI setting for the
#: asynchronous runs) has no headline value we could read, so we take the paper's fixed
#: high-frequency schedule (docs/baselines.md)
ASYNCDRIVER_SCHEDULE = "fixed-3"
#: PlanTF's state perturbation: the share of training samples perturbed (planTF
#: config/data_augmentation/state_perturbation.yaml, augment_prob)
PLANTF_PERTURB_PROB = 0.5
#: Diffusion Planner's state perturbation, the same rule (Diffusion-Planner train_predictor.py:
#: use_data_augment true, augment_prob 0.5; utils/data_augmentation.py StatePerturbation)
DIFFUSION_PERTURB_PROB = 0.5
#: the learned rows of the baselines table as switches of ``_learned`` (rule-based rows aside)
BASELINE_RECIPES: dict[str, dict[str, Any]] = {
    "PlanTF": {"augment": "none", "plantf": True},
    "PLUTO w/o refine": {"augment": "none"},
    "PLUTO": {"augment": "none", "post": "pdm"},
    "AsyncDriver": {"llm": True, "schedule": ASYNCDRIVER_SCHEDULE},
    "Diffusion Planner": {"augment": "none", "diffusion": True},
    "UrbanDriver": {"augment": "none", "urbandriver": True},
    "Ours": {"refine": True, "llm": True},
}


def _learned(table: str, variant: str, seed: int, profile: Profile, modes: tuple[str, ...], *,
             augment: str = "interaction", radius: float = 50.0, refine: bool = False, categories: str = "R0",
             llm: bool = False, gate: bool = True, schedule: str = "adaptive", infer_refine: bool = False,
             post: str = "none", plantf: bool = False, diffusion: bool = False, urbandriver: bool = False,
             llm_model: str | None = None, sources: str = "") -> Cell:
    """A learned-planner cell: the M0..M3 ladder, its ablations and the learned baselines are
    switches of this one recipe.

    ``refine`` trains through the optimizer (and so refines at inference); ``infer_refine`` only
    refines at inference, with a model trained without it; ``post`` is the learned planner's
    post-processing at inference (``pdm``: PLUTO's); ``plantf`` trains PlanTF's network (with its
    state dropout and state perturbation) instead of PLUTO's, ``diffusion`` Diffusion Planner's
    (with its state perturbation), ``urbandriver`` UrbanDriver's (unrolled as the ``urbandriver-tiny``
    preset; no state perturbation: l5kit perturbs only its open-loop model's samples). ``llm_model``
    names a registered pretrained LLM (LoRA, ``profile.pretrained_llm``) for the semantic branch.
    ``sources`` trains on these source groups of the dataset only ("": all, the same model as M1's).
    """
    data = DataOptions(augment=augment, radius=radius, seed=seed if augment == "random" else 0,
                       sample_every=profile.sample_every)
    train = profile.training()
    if plantf:
        from diffplan.model.config import PLANTF_OVERRIDES

        train.update(PLANTF_OVERRIDES, perturb_prob=PLANTF_PERTURB_PROB)
    if diffusion:
        from diffplan.model.config import DIFFUSION_OVERRIDES

        train.update(DIFFUSION_OVERRIDES, perturb_prob=DIFFUSION_PERTURB_PROB)
    if urbandriver:
        from diffplan.model.config import URBANDRIVER_OVERRIDES, URBANDRIVER_TINY_UNROLL

        train.update(URBANDRIVER_OVERRIDES, urbandriver_unroll=URBANDRIVER_TINY_UNROLL)
    if refine:
        train.update(refine=True, refine_categories=categories)
    if sources:
        train.update(train_sources=sources)
    options: dict[str, str] = {"refine": "true"} if infer_refine else {}
    if post != "none":
        options["post"] = post
    llm_options = None
    if llm:
        from diffplan.model.semantics.encoder import FEATURE_DIM

        train.update(semantic_dim=FEATURE_DIM, semantic_gate=gate)
        llm_options = (replace(profile.pretrained_llm, seed=seed, pretrained=llm_model) if llm_model is not None
                       else replace(profile.llm, seed=seed))
        options["schedule"] = schedule
    return Cell(table, variant, seed, "learned", modes, data=data, llm=llm_options, preset=profile.preset,
                train=tuple(sorted(train.items())), options=tuple(sorted(options.items())))


def _rule(table: str, variant: str, planner: str, modes: tuple[str, ...]) -> Cell:
    return Cell(table, variant, None, planner, modes)


def _row_cells(table: TableDef, row: Row, seeds: tuple[int, ...], profile: Profile) -> list[Cell]:
    t, v, modes = table.name, row.variant, table.modes
    rules = {"Log replay": "log-replay", "IDM": "idm", "PDM-Closed": "pdm-closed"}
    if row.absent:
        return []
    if t in ("baselines", "generalization") and v in rules:
        return [_rule(t, v, rules[v], modes)]
    out = []
    for s in seeds:
        if t == "baselines":
            cell = _learned(t, v, s, profile, modes, **BASELINE_RECIPES[v])
        elif t == "components":
            ladder: dict[str, dict[str, Any]] = {"M0": {"augment": "none"}, "M1": {},
                                                 "M1+Opt": {"infer_refine": True}, "M2": {"refine": True},
                                                 "M3*": {"refine": True, "llm": True, "gate": False},
                                                 "M3": {"refine": True, "llm": True},
                                                 "M3" + SMOLLM2: {"refine": True, "llm": True, "llm_model": "smollm2"}}
            kwargs = ladder[v]
            cell = _learned(t, v, s, profile, modes, **kwargs)
        elif t == "residuals":
            cell = _learned(t, v, s, profile, modes, refine=True, categories=v)
        elif t in ("schedules", "scheduler"):
            real = v.endswith(SMOLLM2)
            cell = _learned(t, v, s, profile, modes, refine=True, llm=True, schedule=v.removesuffix(SMOLLM2),
                            llm_model="smollm2" if real else None)
        elif t == "generalization":
            cell = _learned(t, v, s, profile, modes, sources="" if v == "all" else v)
        elif v in ("random", "interaction"):
            cell = _learned(t, v, s, profile, modes, augment=v)
        else:
            cell = _learned(t, v, s, profile, modes, radius=float(v.removeprefix("r=")))
        out.append(cell)
    return out


def table_cells(name: str, seeds: int, profile: Profile = FULL) -> list[Cell]:
    """Every cell of a table, rows in the paper's order, seeds 0 .. seeds-1 for trained rows."""
    if name not in TABLES:
        raise DiffplanError(f"unknown experiment {name!r}; known: {', '.join(TABLES)}")
    if seeds < 1:
        raise DiffplanError(f"--seeds {seeds}: at least one seed")
    table = TABLES[name]
    return [c for row in table.rows for c in _row_cells(table, row, tuple(range(seeds)), profile)]
