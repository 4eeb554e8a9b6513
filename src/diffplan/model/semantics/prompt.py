"""The LLM's text input: a driving-role system prompt and rule-based navigation instructions.

Navigation instructions (SPEC §5, AsyncDriver's rule with the sign fixed): every pose of a path is
labelled by its heading change relative to the current pose, Δθ = wrap(θ_k − θ_now):

- Δθ > 0.5 rad → "turn left" (counter-clockwise: headings are radians counter-clockwise from +x);
- Δθ < −0.5 rad → "turn right";
- else, a per-step displacement ≤ 0.1 m → "stop";
- else "go straight".

Runs of equal labels are merged; each run becomes "<command> in <distance> meters." with the arc
length the run covers (one decimal), except a stop run, which reads "stop." (a distance means
nothing there). The sign does not depend on the side of the road traffic keeps to: in left-hand
traffic (Singapore) a left turn is still counter-clockwise in our right-handed frames (x east,
y north), only tighter. AsyncDriver's data generator labels Δθ > 0.5 as "turn right" while its
planner labels it "turn left"; here both uses share one function.

Training uses the expert future (time-sampled poses, so stops appear); inference uses the first
``REFERENCE_LENGTH_M`` metres of the reference path (1 m spacing, so it never says "stop").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.geometry import wrap_angle

TURN_THRESHOLD_RAD = 0.5  #: |Δθ| above this is a turn
STOP_DISPLACEMENT_M = 0.1  #: a time step moving at most this far is a stop
REFERENCE_LENGTH_M = 30.0  #: inference: instructions from this much of the reference path
COMMANDS = ("go straight", "turn left", "turn right", "stop")
MAP_OPEN, MAP_CLOSE = "<map>", "</map>"  #: the scene tokens are spliced right after MAP_OPEN

DEFAULT_SYSTEM_PROMPT = (
    "Role: you are the scene understanding module of an automated vehicle. You are given the scene "
    "around the ego vehicle, with its own motion, the road users nearby and the lane map, and the "
    "route guidance. Condense what matters for driving the next seconds safely along the route.")
DEFAULT_TEMPLATE = "{system}\nScene: <map></map>\nRoute guidance: {navigation}\nSummary:"


@dataclass(frozen=True)
class PromptConfig:
    """The text around the scene tokens. ``template`` holds ``{system}``, ``{navigation}`` and the
    scene span ``<map></map>`` exactly once each."""

    system: str = DEFAULT_SYSTEM_PROMPT
    template: str = DEFAULT_TEMPLATE

    def __post_init__(self) -> None:
        span = MAP_OPEN + MAP_CLOSE
        for part, count in ((span, self.template.count(span)), ("{system}", self.template.count("{system}")),
                            ("{navigation}", self.template.count("{navigation}"))):
            if count != 1:
                raise DataError("PromptConfig", "template", self.template, f"must contain {part} exactly once")
        if self.template.index("{navigation}") < self.template.index(span):
            raise DataError("PromptConfig", "template", self.template, "{navigation} must follow the scene span")
        if MAP_OPEN in self.system or MAP_CLOSE in self.system:
            raise DataError("PromptConfig", "system", self.system, "must not contain the scene markers")

    def split(self, navigation: str) -> tuple[str, str]:
        """(text up to and including ``<map>``, text from ``</map>`` on) for one instruction."""
        before, after = self.template.split(MAP_OPEN + MAP_CLOSE)
        return before.format(system=self.system) + MAP_OPEN, MAP_CLOSE + after.format(navigation=navigation)

    def chat_messages(self, navigation: str) -> list[dict[str, str]]:
        """The prompt as chat messages: ``system`` is the system message, the template without its
        ``{system}`` placeholder the user message."""
        before, after = self.template.split("{system}")
        user = (before + after).strip().replace("{navigation}", navigation)
        return [{"role": "system", "content": self.system}, {"role": "user", "content": user}]

    def prefix(self) -> str:
        """The part before the scene tokens (the same for every sample)."""
        return self.split("")[0]


@dataclass(frozen=True)
class Maneuver:
    command: str  # one of COMMANDS
    distance_m: float

    def phrase(self) -> str:
        return "stop." if self.command == "stop" else f"{self.command} in {self.distance_m:.1f} meters."


def label_steps(heading_change: NDArray[np.floating], step_length: NDArray[np.floating]) -> list[str]:
    """One command per pose from its heading change relative to now (rad) and the length of the
    step that reached it (m)."""
    dth = wrap_angle(np.asarray(heading_change, dtype=np.float64))
    out = []
    for d, step in zip(dth, np.asarray(step_length, dtype=np.float64)):
        if d > TURN_THRESHOLD_RAD:
            out.append("turn left")
        elif d < -TURN_THRESHOLD_RAD:
            out.append("turn right")
        elif step <= STOP_DISPLACEMENT_M:
            out.append("stop")
        else:
            out.append("go straight")
    return out


def merge_runs(labels: list[str], step_length: NDArray[np.floating]) -> list[Maneuver]:
    """Consecutive equal labels as one maneuver covering the sum of their step lengths."""
    out: list[Maneuver] = []
    for label, step in zip(labels, np.asarray(step_length, dtype=np.float64)):
        if out and out[-1].command == label:
            out[-1] = Maneuver(label, out[-1].distance_m + float(step))
        else:
            out.append(Maneuver(label, float(step)))
    return out


def maneuvers(xy: NDArray[np.floating], heading: NDArray[np.floating], start: NDArray[np.floating],
              start_heading: float) -> list[Maneuver]:
    """Maneuvers of a path of poses (K, 2), (K,) after a start pose (2,), θ_now."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return []
    prev = np.concatenate([np.asarray(start, dtype=np.float64).reshape(1, 2), pts[:-1]])
    steps = np.linalg.norm(pts - prev, axis=-1)
    labels = label_steps(np.asarray(heading, dtype=np.float64) - start_heading, steps)
    return merge_runs(labels, steps)


def _valid_prefix(valid: NDArray[np.bool_]) -> int:
    """Length of the leading run of True (a path stops at its first gap)."""
    v = np.asarray(valid, dtype=bool)
    return int(np.argmin(v)) if not v.all() else len(v)


def from_future(ego_future: NDArray[np.floating], valid: NDArray[np.bool_]) -> list[Maneuver]:
    """Training: the expert future (F, >= 3) x, y, θ in the subject frame (now = origin, θ = 0)."""
    n = _valid_prefix(valid)
    fut = np.asarray(ego_future, dtype=np.float64)[:n]
    return maneuvers(fut[:, :2], fut[:, 2], np.zeros(2), 0.0)


def from_reference(points: NDArray[np.floating], heading: NDArray[np.floating], valid: NDArray[np.bool_],
                   length_m: float = REFERENCE_LENGTH_M) -> list[Maneuver]:
    """Inference: the reference path (S, 2), (S,) in the subject frame, its first ``length_m``
    metres. Poses after the first are labelled (the path starts at the subject's projection)."""
    n = _valid_prefix(valid)
    pts = np.asarray(points, dtype=np.float64)[:n]
    if len(pts) < 2:
        return []
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=-1))])
    keep = int(np.searchsorted(s, length_m, side="right"))
    pts, hd = pts[:keep], np.asarray(heading, dtype=np.float64)[:n][:keep]
    return maneuvers(pts[1:], hd[1:], pts[0], 0.0)


def from_reference_lines(points: NDArray[np.floating], heading: NDArray[np.floating],
                         point_valid: NDArray[np.bool_], line_valid: NDArray[np.bool_],
                         length_m: float = REFERENCE_LENGTH_M) -> list[Maneuver]:
    """``from_reference`` on the first real line of a sample's reference lines (R, S, ...) (the
    feature builder puts the subject's own lane first); [] without one."""
    lines = np.flatnonzero(np.asarray(line_valid, dtype=bool) & np.asarray(point_valid, dtype=bool).any(-1))
    if len(lines) == 0:
        return []
    r = int(lines[0])
    return from_reference(points[r], heading[r], point_valid[r], length_m)


def instruction_text(items: list[Maneuver]) -> str:
    """The phrases joined by spaces ("" for an empty path)."""
    return " ".join(m.phrase() for m in items)


def commands_of(items: list[Maneuver]) -> tuple[str, ...]:
    return tuple(m.command for m in items)
