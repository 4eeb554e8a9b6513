"""Surrounding-agent-centric data augmentation (paper §III-B, SPEC §4).

One log gives planning samples at fixed sample times (every ``sample_every`` steps, 1 s by
default, from the first step with a full history to the last with a full future). At each sample
time there is one *original* sample and, with augmentation, extra samples re-centred on
surrounding vehicles.

Original subject:
- logs with a recorded ego (nuScenes, AV2): the ego;
- ego-less logs (TAF-BW, SUMO): one *designated ego* per episode window. Episode windows split the
  sample times into consecutive blocks of ``episode_steps`` (20 s of log time, the length of a
  nuScenes scene). The designated ego is the vehicle that passes the track filters at the most
  sample times of the window (the longest usable track through it), ties broken by the smaller
  id. The rule never looks at interaction value, so ``none`` means the same on every source: at
  most one sample per sample time.
Every subject, original or augmented, passes the same track filters (``track_filter``) over its
whole sample window (history + now + future).

Subject rule (``subjects``):
- ``designated`` (the default, and the rule of the paper's augmentation tables): the original
  subject above, plus the augmentation targets;
- ``all``: every vehicle that passes the filters at a sample time is a training subject (the
  recorded ego too). The designated subject and the augmentation targets keep their role and
  behaviours; every other usable vehicle is added with ``rule = "all"``. This is how the
  ego-less drone logs (TAF-BW, SinD, highD, exiD) give a training set two orders of magnitude
  larger than one ego per log would.

Futures shorter than the horizon (``min_future_steps`` < ``future_steps``): a vehicle that leaves
the recorded area (highD's 420 m section: median 9 s in view) can still be a subject when it is
observed for at least ``min_future_steps`` after now; the filters then run over the observed part
and the steps beyond it are masked out of the imitation target (``ego_future_valid``), as nuPlan's
feature builders mask a future the log does not have. The default keeps the full horizon.

Augmentation (at sample times that have an original sample): candidates are the other vehicles
observed now within ``radius_m`` of the original subject that pass the filters.
- ``interaction``: candidates showing at least one of the five behaviours (``detect_behaviours``
  over now and the future horizon), most behaviours first, then nearest, capped at
  ``max_targets`` per sample time when that is > 0;
- ``random``: the same number of candidates as ``interaction`` would select at that sample time,
  drawn uniformly among all filtered candidates with a generator seeded by (seed, recording,
  step), so the ablation compares the selection rule and not the sample count;
- ``none``: no extra samples.
Re-centring (Eq. 1) makes the target the planning subject (``Scenario.ego_id``) with its own route
(its logged path matched to lanes); the original ego stays in the scene as an ordinary agent. The
features are then built in the target's frame by ``diffplan.features``.
"""

from __future__ import annotations

import itertools
import zlib
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.geometry import wrap_angle
from diffplan.scenario.datatypes import DT, FUTURE_STEPS, HISTORY_STEPS, AgentTracks, AgentType, LaneMap, Scenario
from diffplan.scenario.mapmatch import match_path, route_from_path

Mode = Literal["none", "interaction", "random"]
MODES: tuple[str, ...] = get_args(Mode)
SubjectRule = Literal["designated", "all"]
SUBJECT_RULES: tuple[str, ...] = get_args(SubjectRule)
#: The interaction behaviours in priority order (the names used in reports and the dataset index).
BEHAVIOURS = ("lane_change", "intersection", "low_ttc", "high_lateral_accel", "high_speed")
FILTER_REASONS = ("validity", "continuity", "plausibility")


@dataclass(frozen=True)
class FilterConfig:
    """Track filters over a sample window (see ``track_filter``)."""

    max_step_jump_m: float = 5.0  # continuity: a larger move in one 0.1 s step is a teleport
    max_heading_step_rad: float = 1.0  # continuity: a larger heading change in one step is a box flip
    max_speed_mps: float = 40.0  # plausibility
    max_accel_mps2: float = 8.0  # plausibility, on the smoothed speed (beyond any car's brakes)
    max_yaw_rate: float = 1.2  # plausibility, rad/s on smoothed heading differences
    smooth_steps: int = 5  # moving-average window (0.5 s) before differentiating


@dataclass(frozen=True)
class BehaviourConfig:
    """Thresholds of the five behaviour rules (see ``detect_behaviours``)."""

    lane_run_steps: int = 5  # lane change: a lane must be held this many steps to count (matching noise)
    intersection_travel_m: float = 5.0  # intersection: distance driven on intersection lanes
    turn_rad: float = float(np.radians(45.0))  # intersection: a net heading change this large is a turn
    ttc_s: float = 2.0  # low TTC: constant-velocity time to collision below this
    ttc_lookahead_s: float = 3.0  # low TTC: projection horizon (nuPlan's)
    ttc_every_steps: int = 5  # low TTC: evaluated every 0.5 s of the horizon
    lateral_accel_mps2: float = 2.0  # high lateral acceleration, smoothed |a_lat|
    high_speed_mps: float = 12.0  # high speed (the scenario-type rule's threshold)
    smooth_steps: int = 5


@dataclass(frozen=True)
class AugmentConfig:
    mode: Mode = "interaction"
    radius_m: float = 50.0  # screening radius around the original subject
    sample_every: int = 10  # steps between sample times (1 s)
    episode_steps: int = 200  # ego-less logs: one designated ego per 20 s of sample times
    history_steps: int = HISTORY_STEPS
    future_steps: int = FUTURE_STEPS
    max_targets: int = 0  # per sample time in interaction mode; 0 = every qualifying candidate
    seed: int = 0
    subjects: SubjectRule = "designated"
    min_future_steps: int = FUTURE_STEPS  # a subject must be observed this long after now (<= future_steps)
    filters: FilterConfig = FilterConfig()
    behaviours: BehaviourConfig = BehaviourConfig()

    def check(self) -> AugmentConfig:
        if self.mode not in MODES:
            raise DataError("<options>", "augment", self.mode, f"unknown mode; use one of {', '.join(MODES)}")
        if not np.isfinite(self.radius_m) or self.radius_m <= 0:
            raise DataError("<options>", "radius", self.radius_m, "the screening radius must be a positive number")
        for name in ("sample_every", "episode_steps"):
            if getattr(self, name) < 1:
                raise DataError("<options>", name, getattr(self, name), "must be >= 1")
        if self.max_targets < 0:
            raise DataError("<options>", "max_targets", self.max_targets, "must be >= 0")
        if self.subjects not in SUBJECT_RULES:
            raise DataError("<options>", "subjects", self.subjects,
                            f"unknown rule; use one of {', '.join(SUBJECT_RULES)}")
        if not 1 <= self.min_future_steps <= self.future_steps:
            raise DataError("<options>", "min_future_steps", self.min_future_steps,
                            f"must be between 1 and the horizon ({self.future_steps} steps)")
        return self


@dataclass(frozen=True)
class SampleSpec:
    """One planning sample of a log: subject track, time step, and why it was chosen."""

    subject_id: str
    step: int
    augmented: bool
    behaviours: tuple[str, ...] = ()
    distance_m: float = 0.0  # from the original subject at t = 0 (0 for the original itself)
    rule: str = "designated"  # "designated" (original or augmentation target) or "all" (every-vehicle rule)


@dataclass(frozen=True)
class AugmentationReport:
    """What augmentation did: samples per source, samples added per source and per behaviour (one
    added sample counts once for every behaviour it shows), candidates screened and filter rejections."""

    mode: str
    radius_m: float
    original: int = 0
    added: int = 0
    samples_per_source: dict[str, int] = field(default_factory=dict)
    added_per_source: dict[str, int] = field(default_factory=dict)
    added_per_behaviour: dict[str, int] = field(default_factory=dict)
    candidates: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return self.original + self.added


def combine(reports: Iterable[AugmentationReport], mode: str, radius_m: float) -> AugmentationReport:
    """The sum of per-log reports."""
    out = AugmentationReport(mode=mode, radius_m=radius_m, added_per_behaviour=dict.fromkeys(BEHAVIOURS, 0),
                             rejected=dict.fromkeys(FILTER_REASONS, 0))
    def add(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
        return {k: a.get(k, 0) + b.get(k, 0) for k in dict.fromkeys([*a, *b])}

    for r in reports:
        out = replace(out, original=out.original + r.original, added=out.added + r.added,
                      candidates=out.candidates + r.candidates,
                      samples_per_source=add(out.samples_per_source, r.samples_per_source),
                      added_per_source=add(out.added_per_source, r.added_per_source),
                      added_per_behaviour=add(out.added_per_behaviour, r.added_per_behaviour),
                      rejected=add(out.rejected, r.rejected))
    return out


# ------------------------------------------------------------------ track filters

def moving_average(x: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """Centred moving average over k steps (edges average what is there)."""
    if k <= 1 or len(x) == 0:
        return np.asarray(x, dtype=np.float64)
    kernel = np.ones(k)
    return np.convolve(x, kernel, mode="same") / np.convolve(np.ones(len(x)), kernel, mode="same")


def central_difference(x: NDArray[np.float64], wrap: bool = False) -> NDArray[np.float64]:
    """Eq. 2 at the interior steps: (x[t+1] - x[t-1]) / (2 dt), the angle difference wrapped."""
    d = x[2:] - x[:-2]
    return (wrap_angle(d) if wrap else d) / (2.0 * DT)


def track_filter(tr: AgentTracks, row: int, start: int, stop: int, cfg: FilterConfig = FilterConfig()) -> str | None:
    """Why track ``row`` is unusable as a planning subject over steps [start, stop), or None.

    validity: observed at every step. continuity: no step moves more than max_step_jump_m and no
    heading changes more than max_heading_step_rad in one step (a flipped box). plausibility:
    speed <= max_speed_mps; |a| <= max_accel_mps2 from the smoothed speed; |yaw rate| <=
    max_yaw_rate from smoothed heading differences (Eq. 2, wrapped).
    """
    if start < 0 or stop > tr.num_steps or not tr.valid[row, start:stop].all():
        return "validity"
    x, y, h = tr.x[row, start:stop], tr.y[row, start:stop], tr.heading[row, start:stop]
    jumps = np.hypot(np.diff(x), np.diff(y))
    flips = np.abs(wrap_angle(np.diff(h)))
    if float(jumps.max(initial=0.0)) > cfg.max_step_jump_m or float(flips.max(initial=0.0)) > cfg.max_heading_step_rad:
        return "continuity"
    speed = np.hypot(tr.vx[row, start:stop], tr.vy[row, start:stop])
    accel = central_difference(moving_average(speed, cfg.smooth_steps))
    yaw = moving_average(central_difference(h, wrap=True), cfg.smooth_steps)
    if (float(speed.max()) > cfg.max_speed_mps or float(np.abs(accel).max(initial=0.0)) > cfg.max_accel_mps2
            or float(np.abs(yaw).max(initial=0.0)) > cfg.max_yaw_rate):
        return "plausibility"
    return None


# ------------------------------------------------------------------ behaviour rules

def _runs(lanes: Sequence[str | None], min_run: int) -> list[str]:
    """Lane ids of the consecutive runs at least ``min_run`` steps long (None and short runs dropped)."""
    out: list[str] = []
    i = 0
    while i < len(lanes):
        j = i
        while j < len(lanes) and lanes[j] == lanes[i]:
            j += 1
        lid = lanes[i]
        if lid is not None and j - i >= min_run and (not out or out[-1] != lid):
            out.append(lid)
        i = j
    return out


def changes_lane(lane_map: LaneMap, lanes: Sequence[str | None], min_run: int = 1) -> bool:
    """Lane change: two consecutive matched lanes (each held >= min_run steps) are left/right neighbours."""
    seq = _runs(lanes, min_run)
    for a, b in itertools.pairwise(seq):
        lane = lane_map.lanes[a]
        if b in lane.left_neighbors or b in lane.right_neighbors:
            return True
    return False


def _circular_mean(h: NDArray[np.float64]) -> float:
    return float(np.arctan2(np.sin(h).mean(), np.cos(h).mean()))


def traverses_intersection(lane_map: LaneMap, lanes: Sequence[str | None], xy: NDArray[np.float64],
                           heading: NDArray[np.float64], min_travel_m: float, turn_rad: float) -> bool:
    """Intersection traversal or turn: the track moves >= min_travel_m while matched to
    intersection lanes (so a car waiting inside a large junction area does not count), or its
    heading changes by >= turn_rad between the first and the last 0.5 s (circular means; for maps
    without intersection flags and turns off the lane graph)."""
    inside = np.array([lid is not None and lane_map.lanes[lid].is_intersection for lid in lanes], bool)
    if len(inside) >= 2:
        steps = np.hypot(*np.diff(xy, axis=0).T)
        if float(steps[inside[1:] & inside[:-1]].sum()) >= min_travel_m:
            return True
    if len(heading) < 2:
        return False
    k = min(5, len(heading))
    return abs(float(wrap_angle(_circular_mean(heading[-k:]) - _circular_mean(heading[:k])))) >= turn_rad


def _overlap(d: NDArray[np.float64], ha: NDArray[np.float64], la: NDArray[np.float64], wa: NDArray[np.float64],
             hb: NDArray[np.float64], lb: NDArray[np.float64], wb: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Separating-axis test of boxes A (centred at the origin) against boxes B at offsets d (..., 2);
    the box parameters broadcast against d's leading dimensions."""
    axes = [(np.cos(ha), np.sin(ha)), (-np.sin(ha), np.cos(ha)), (np.cos(hb), np.sin(hb)), (-np.sin(hb), np.cos(hb))]
    separated = np.zeros(d.shape[:-1], bool)
    for ux, uy in axes:
        ra = la / 2 * np.abs(np.cos(ha) * ux + np.sin(ha) * uy) + wa / 2 * np.abs(-np.sin(ha) * ux + np.cos(ha) * uy)
        rb = lb / 2 * np.abs(np.cos(hb) * ux + np.sin(hb) * uy) + wb / 2 * np.abs(-np.sin(hb) * ux + np.cos(hb) * uy)
        separated |= np.abs(d[..., 0] * ux + d[..., 1] * uy) > ra + rb
    return ~separated


def min_ttc(tr: AgentTracks, row: int, steps: Iterable[int], lookahead_s: float = 3.0) -> float:
    """Smallest time to collision of track ``row`` with any other observed track at the given steps.

    Both boxes move at their velocity at that step with fixed heading, sampled every DT up to
    ``lookahead_s`` (nuPlan's projection); TTC is the first sampled time the oriented boxes overlap.
    Pairs that already overlap at the step are skipped (a tracking overlap, not an interaction).
    inf when nothing collides.
    """
    ks = np.array([k for k in steps if tr.valid[row, k]], dtype=np.intp)
    m = np.flatnonzero(np.arange(tr.num_agents) != row)
    if len(ks) == 0 or len(m) == 0:
        return float("inf")
    taus = np.arange(0.0, lookahead_s + 1e-9, DT)
    sub = {f: getattr(tr, f)[:, ks] for f in ("x", "y", "vx", "vy", "heading", "length", "width")}
    rel_p = np.stack([sub["x"][m] - sub["x"][row], sub["y"][m] - sub["y"][row]], -1)  # (M, K, 2)
    rel_v = np.stack([sub["vx"][m] - sub["vx"][row], sub["vy"][m] - sub["vy"][row]], -1)
    reach = (np.hypot(sub["length"][m], sub["width"][m]) + np.hypot(sub["length"][row], sub["width"][row])) / 2
    near = np.linalg.norm(rel_p, axis=-1) - np.linalg.norm(rel_v, axis=-1) * lookahead_s <= reach
    pm, pk = np.nonzero(near & tr.valid[m][:, ks])  # candidate pairs (other, step)
    if len(pm) == 0:
        return float("inf")
    d = rel_p[pm, pk][:, None, :] + rel_v[pm, pk][:, None, :] * taus[None, :, None]  # (P, taus, 2)
    hit = _overlap(d, sub["heading"][row, pk][:, None], sub["length"][row, pk][:, None],
                   sub["width"][row, pk][:, None], sub["heading"][m[pm], pk][:, None],
                   sub["length"][m[pm], pk][:, None], sub["width"][m[pm], pk][:, None])
    hit = hit[~hit[:, 0] & hit.any(axis=1)]
    return float(taus[np.argmax(hit, axis=1)].min()) if len(hit) else float("inf")


def lateral_acceleration(vx: NDArray[np.float64], vy: NDArray[np.float64], smooth: int = 5) -> NDArray[np.float64]:
    """Smoothed lateral acceleration (T - 2,) at the interior steps: (v x a) / |v| with a by
    central differences of the velocity vector (|v| floored at 1 m/s: heading is noise when slow)."""
    ax, ay = central_difference(vx), central_difference(vy)
    v = np.maximum(np.hypot(vx[1:-1], vy[1:-1]), 1.0)
    return moving_average((vx[1:-1] * ay - vy[1:-1] * ax) / v, smooth)


def detect_behaviours(log: Scenario, row: int, step: int, lanes: Sequence[str | None],
                      cfg: BehaviourConfig = BehaviourConfig(), horizon: int = FUTURE_STEPS) -> tuple[str, ...]:
    """The behaviours of track ``row`` over steps [step, step + horizon] (now and the future), in
    BEHAVIOURS order. ``lanes`` are its matched lanes over those steps.

    lane_change: ``changes_lane`` with runs of >= lane_run_steps; intersection:
    ``traverses_intersection``; low_ttc: ``min_ttc`` < ttc_s evaluated every ttc_every_steps;
    high_lateral_accel: max smoothed |a_lat| >= lateral_accel_mps2; high_speed: max smoothed speed
    >= high_speed_mps.
    """
    tr = log.tracks
    stop = min(step + horizon + 1, tr.num_steps)
    sl = slice(step, stop)
    found = []
    if changes_lane(log.map, lanes, cfg.lane_run_steps):
        found.append("lane_change")
    xy = np.stack([tr.x[row, sl], tr.y[row, sl]], -1)
    if traverses_intersection(log.map, lanes, xy, tr.heading[row, sl], cfg.intersection_travel_m, cfg.turn_rad):
        found.append("intersection")
    if min_ttc(tr, row, range(step, stop, cfg.ttc_every_steps), cfg.ttc_lookahead_s) < cfg.ttc_s:
        found.append("low_ttc")
    # one step either side so the central differences cover the whole horizon
    lo, hi = max(step - 1, 0), min(stop + 1, tr.num_steps)
    if len(range(lo, hi)) >= 3:
        lat = lateral_acceleration(tr.vx[row, lo:hi], tr.vy[row, lo:hi], cfg.smooth_steps)
        if float(np.abs(lat).max()) >= cfg.lateral_accel_mps2:
            found.append("high_lateral_accel")
    if float(moving_average(np.hypot(tr.vx[row, sl], tr.vy[row, sl]), cfg.smooth_steps).max()) >= cfg.high_speed_mps:
        found.append("high_speed")
    return tuple(found)


def behaviours_at(log: Scenario, subject_id: str, step: int, cfg: BehaviourConfig = BehaviourConfig(),
                  horizon: int = FUTURE_STEPS) -> tuple[str, ...]:
    """``detect_behaviours`` of one track, its lanes matched over the horizon's observed steps."""
    tr = log.tracks
    row = tr.index[subject_id]
    stop = min(step + horizon + 1, tr.num_steps)
    ok = np.flatnonzero(tr.valid[row, step:stop]) + step
    lanes: list[str | None] = [None] * (stop - step)
    if len(ok) and log.map.lanes:
        for k, lid in zip(ok, match_path(log.map, np.stack([tr.x[row, ok], tr.y[row, ok]], -1), tr.heading[row, ok])):
            lanes[int(k) - step] = lid
    return detect_behaviours(log, row, step, lanes, cfg, horizon)


# ------------------------------------------------------------------ sampling a log

def sample_steps(num_steps: int, cfg: AugmentConfig) -> range:
    """Sample times: every sample_every steps with a full history before and at least
    ``min_future_steps`` of log after (the full future by default)."""
    return range(cfg.history_steps, num_steps - cfg.min_future_steps, cfg.sample_every)


class _LogView:
    """Per-log caches: filter verdicts per (row, step) and each vehicle's matched lanes."""

    def __init__(self, log: Scenario, cfg: AugmentConfig) -> None:
        self.log, self.cfg = log, cfg
        self.tracks = log.tracks
        self._verdict: dict[tuple[int, int], str | None] = {}
        self._lanes: dict[int, list[str | None]] = {}

    def future_stop(self, row: int, step: int) -> int:
        """End (exclusive) of the sample window: the full horizon, or with ``min_future_steps`` <
        ``future_steps`` the end of the track's observed run when that comes first (never before
        ``step + min_future_steps + 1``: a shorter run fails the validity filter)."""
        c, tr = self.cfg, self.tracks
        full = step + c.future_steps + 1
        if c.min_future_steps >= c.future_steps:
            return full
        stop = min(full, tr.num_steps)
        gaps = np.flatnonzero(~tr.valid[row, step:stop])
        end = step + int(gaps[0]) if len(gaps) else stop
        return max(end, step + c.min_future_steps + 1)

    def verdict(self, row: int, step: int) -> str | None:
        key = (row, step)
        if key not in self._verdict:
            c = self.cfg
            self._verdict[key] = track_filter(self.tracks, row, step - c.history_steps, self.future_stop(row, step),
                                              c.filters)
        return self._verdict[key]

    def lanes(self, row: int, start: int, stop: int) -> list[str | None]:
        """Matched lanes of a track over [start, stop), matched once over all its observed steps."""
        if row not in self._lanes:
            tr = self.tracks
            ok = np.flatnonzero(tr.valid[row])
            matched = match_path(self.log.map, np.stack([tr.x[row, ok], tr.y[row, ok]], -1), tr.heading[row, ok]) \
                if len(ok) and self.log.map.lanes else [None] * len(ok)
            full: list[str | None] = [None] * tr.num_steps
            for i, lid in zip(ok, matched):
                full[int(i)] = lid
            self._lanes[row] = full
        return self._lanes[row][start:stop]

    def behaviours(self, row: int, step: int) -> tuple[str, ...]:
        stop = self.future_stop(row, step)
        return detect_behaviours(self.log, row, step, self.lanes(row, step, stop), self.cfg.behaviours,
                                 stop - step - 1)


def _vehicle_rows(tr: AgentTracks) -> NDArray[np.intp]:
    return np.flatnonzero(tr.types == AgentType.VEHICLE)


def designated_subjects(view: _LogView, steps: Sequence[int]) -> dict[int, int]:
    """Sample step -> subject row: the recorded ego, or one designated ego per episode window."""
    log, cfg = view.log, view.cfg
    if log.ego_id is not None:
        ego = log.ego_index
        return {c: ego for c in steps if view.verdict(ego, c) is None}
    out: dict[int, int] = {}
    rows = _vehicle_rows(view.tracks)
    ids = view.tracks.ids
    episodes: dict[int, list[int]] = {}
    for c in steps:
        episodes.setdefault((c - cfg.history_steps) // cfg.episode_steps, []).append(c)
    for cs in episodes.values():
        usable = {int(r): [c for c in cs if view.verdict(int(r), c) is None] for r in rows}
        usable = {r: v for r, v in usable.items() if v}
        if not usable:
            continue
        chosen = min(usable, key=lambda r: (-len(usable[r]), str(ids[r])))
        out.update(dict.fromkeys(usable[chosen], chosen))
    return out


def _rng(seed: int, recording: str, step: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(recording.encode()), step])


def _targets(view: _LogView, subject: int, step: int, report: Counter[str]) -> list[SampleSpec]:
    """Augmented samples at one sample time (see the module docstring for the modes)."""
    cfg, tr = view.cfg, view.tracks
    rows = _vehicle_rows(tr)
    rows = rows[(rows != subject) & tr.valid[rows, step]]
    dist = np.hypot(tr.x[rows, step] - tr.x[subject, step], tr.y[rows, step] - tr.y[subject, step])
    rows, dist = rows[dist <= cfg.radius_m], dist[dist <= cfg.radius_m]
    passed: list[tuple[int, float]] = []
    for r, d in zip(rows, dist):
        report["candidates"] += 1
        why = view.verdict(int(r), step)
        if why is None:
            passed.append((int(r), float(d)))
        else:
            report[why] += 1
    scored = [(r, d, view.behaviours(r, step)) for r, d in passed]
    chosen = sorted((s for s in scored if s[2]), key=lambda s: (-len(s[2]), s[1], str(tr.ids[s[0]])))
    if cfg.max_targets:
        chosen = chosen[:cfg.max_targets]
    if cfg.mode == "random":
        pick = _rng(cfg.seed, view.log.metadata.recording, step).choice(len(scored), size=len(chosen), replace=False)
        chosen = [scored[i] for i in sorted(pick)]
    return [SampleSpec(str(tr.ids[r]), step, True, b, d) for r, d, b in chosen]


def _every_vehicle(view: _LogView, step: int, taken: set[str]) -> list[SampleSpec]:
    """The ``all`` subject rule at one sample time: every other vehicle observed now that passes
    the filters, in row order (distance from the original subject recorded for reference)."""
    tr = view.tracks
    rows = _vehicle_rows(tr)
    rows = rows[tr.valid[rows, step]]
    out = []
    for r in rows:
        sid = str(tr.ids[r])
        if sid not in taken and view.verdict(int(r), step) is None:
            out.append(SampleSpec(sid, step, True, rule="all"))
    return out


def plan_samples(log: Scenario, cfg: AugmentConfig = AugmentConfig()) -> tuple[list[SampleSpec], AugmentationReport]:
    """Every planning sample of a whole log (original and augmented) and the log's report."""
    cfg.check()
    view = _LogView(log, cfg)
    steps = list(sample_steps(log.num_steps, cfg))
    subjects = designated_subjects(view, steps)
    tr = log.tracks
    specs: list[SampleSpec] = []
    counts: Counter[str] = Counter()
    for c in steps:
        if c not in subjects:
            continue
        here = [SampleSpec(str(tr.ids[subjects[c]]), c, False)]
        if cfg.mode != "none":
            here += _targets(view, subjects[c], c, counts)
        if cfg.subjects == "all":
            here += _every_vehicle(view, c, {s.subject_id for s in here})
        specs += here
    added = [s for s in specs if s.augmented]
    per_behaviour = Counter(b for s in added for b in s.behaviours)
    src = log.metadata.source
    report = AugmentationReport(
        mode=cfg.mode, radius_m=cfg.radius_m, original=len(specs) - len(added), added=len(added),
        samples_per_source={src: len(specs)}, added_per_source={src: len(added)},
        added_per_behaviour={b: per_behaviour.get(b, 0) for b in BEHAVIOURS}, candidates=counts["candidates"],
        rejected={k: counts.get(k, 0) for k in FILTER_REASONS})
    return specs, report


# ------------------------------------------------------------------ re-centring

def logged_route(log: Scenario, row: int, step: int, history_steps: int = HISTORY_STEPS,
                 future_steps: int = FUTURE_STEPS) -> tuple[str, ...]:
    """A track's route: its logged path over [step - history, step + future] matched to lanes."""
    tr = log.tracks
    lo, hi = max(0, step - history_steps), min(tr.num_steps, step + future_steps + 1)
    ok = np.flatnonzero(tr.valid[row, lo:hi]) + lo
    if len(ok) < 2 or not log.map.lanes:
        return ()
    return route_from_path(log.map, np.stack([tr.x[row, ok], tr.y[row, ok]], -1), tr.heading[row, ok])


def recenter(log: Scenario, spec: SampleSpec, cfg: AugmentConfig = AugmentConfig()) -> Scenario:
    """The log with the sample's subject as its ego (Eq. 1 is applied by the feature builder in
    this ego's frame), its own logged route, and the sample step as the current step. The original
    ego, if any, stays among the tracks as an ordinary agent."""
    if spec.subject_id not in log.tracks.index:
        raise DataError(log.id, "subject_id", spec.subject_id, "no such track in the log")
    row = log.tracks.index[spec.subject_id]
    if not 0 <= spec.step < log.num_steps or not log.tracks.valid[row, spec.step]:
        raise DataError(log.id, "step", spec.step, f"track {spec.subject_id!r} is not observed at this step")
    route = log.route if spec.subject_id == log.ego_id and log.route else \
        logged_route(log, row, spec.step, cfg.history_steps, cfg.future_steps)
    return replace(log, ego_id=spec.subject_id, route=route, current_step=spec.step)
