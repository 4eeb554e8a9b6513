"""An evaluation's run record (``evaluation.rollout.Rollout``) as an MCAP file for Foxglove.

``diffplan evaluate … --mcap DIR`` writes one file per scenario with ``McapRecorder``'s topics:
the map once at t = 0, then per simulated step (k · 0.1 s) the ego (box centre), the agents seen
at that step, the traffic lights (on their stop lines) and the plan with its candidates (every
executed step, so one plan fewer than steps) with the agents' futures the planner predicted
(``/planner/predictions``, at the record's 1 s spacing), and the ``/ego/state`` time series. For a
planner with an LLM (M3) every LLM feature update is a ``/llm/feature`` message (``call`` = the
n-th update, ``iteration``, ``norm``, ``age_s`` = 0: in the evaluation the feature is made inside
the step it serves, ``llm_ms``) and a ``/scheduler/complexity`` message (``complexity`` C_t, 0 for
a fixed schedule, ``reuse_frames``, ``reuse_s``), the same fields as the SIL's recording. The record
keeps every ``PLAN_STRIDE``-th plan point (0.4 s apart), so the plans drawn are those points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from diffplan.evaluation.rollout import Rollout
from diffplan.viz.mcap_record import McapRecorder, llm_update_series


def _finite_prefix(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """The leading finite rows of a NaN-padded (K, 2) path."""
    ok = np.asarray(np.isfinite(points).all(axis=-1))
    end = int(np.argmin(ok)) if not ok.all() else int(ok.shape[0])
    return points[:end]


def write_rollout_mcap(record: Rollout, path: str | Path) -> Path:
    """Write ``record`` as ``path`` (atomically); returns the path."""
    meta = {"scenario_id": record.scenario_id, "scenario_type": record.scenario_type, "source": record.source,
            "planner": record.planner, "mode": record.mode, "score": f"{record.score:.6f}",
            "failure": record.failure}
    m = record.map
    with McapRecorder(path, metadata=meta) as rec:
        rec.map(0.0, m.centerlines, m.boundaries, m.drivable, m.crosswalks, m.route)
        length, width = record.ego_size
        ids = np.asarray(record.agent_ids, dtype=object)
        for k, t in enumerate(record.times):
            t = float(t)
            x, y, heading, speed = (float(v) for v in record.ego[k])
            rec.ego(t, x, y, heading, speed, length, width)
            seen = np.isfinite(record.agents[:, k]).all(axis=-1)
            a = record.agents[seen, k]
            size = record.agent_size[seen]
            rec.agents(t, [str(i) for i in ids[seen]], record.agent_types[seen], a[:, 0], a[:, 1], a[:, 2],
                       size[:, 0], size[:, 1])
            if m.stop_lines:
                rec.lights(t, m.stop_lines, record.lights[k])
            if k < len(record.plans):
                plan = _finite_prefix(record.plans[k])
                if len(plan) >= 2:
                    kept = [c for c in (_finite_prefix(c) for c in record.candidates[k]) if len(c) >= 2]
                    n = min((len(c) for c in kept), default=0)
                    rec.plan(t, plan, np.stack([c[:n] for c in kept]) if kept else None)
                if record.predictions.shape[1]:  # a planner that predicts: every step, so none go stale
                    futures = [_finite_prefix(q) for q in record.predictions[k]]
                    drawn = [i for i, q in enumerate(futures) if len(q) >= 2]
                    rec.predictions(t, [futures[i] for i in drawn], record.prediction_types[k][drawn])
        for call, (step, complexity, reuse, llm_ms, norm) in enumerate(record.semantic, 1):
            t = float(record.times[int(step)])
            for topic, values in llm_update_series(call, int(step), norm, 0.0, llm_ms, complexity, int(reuse)):
                rec.series(t, topic, values)
    return Path(path)
