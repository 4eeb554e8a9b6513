"""Rollout animations of closed-loop runs (GIF, or MP4 when imageio-ffmpeg is installed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Polygon as MplPolygon

from diffplan.geometry import box_corners, shift_along_heading
from diffplan.planning.interface import Trajectory
from diffplan.scenario.datatypes import AgentType
from diffplan.sim.datatypes import SimulationLog
from diffplan.viz.bev import AGENT_COLORS, EGO_COLOR, draw_map, draw_scale_bar

PLAN_COLOR = "#1f77b4"


def _draw_plan(ax: Axes, traj: Trajectory, d: float) -> None:
    """A step's plan (box centres), its candidates and the agents' predicted futures."""
    if traj.predictions is not None:
        for xy, t in zip(traj.predictions.xy, traj.predictions.types):
            ax.plot(xy[:, 0], xy[:, 1], color=AGENT_COLORS.get(AgentType(int(t)), "#7f7f7f"), lw=0.8, ls="--",
                    alpha=0.8, zorder=3)
    if traj.candidates is not None:
        for i, c in enumerate(shift_along_heading(np.asarray(traj.candidates), d)):
            ax.plot(c[:, 0], c[:, 1], color=PLAN_COLOR, lw=0.7, alpha=0.35, zorder=3,
                    label="candidates" if i == 0 else None)
    p = shift_along_heading(np.asarray(traj.poses), d)
    ax.plot(p[:, 0], p[:, 1], color=PLAN_COLOR, lw=2.0, zorder=5, label="plan")


def animate_log(log: SimulationLog, path: str | Path, extent: float = 45.0, every: int = 2, fps: int = 5,
                title: str = "", plans: Sequence[Trajectory] = ()) -> Path:
    """Write the run frame by frame: map and lights on their stop lines, agents as the ego saw
    them (coloured by type), the ego box, its driven trail, the logged expert path, a scale bar
    and, with ``plans`` (``RunResult.plans``), the plan made at each step, the candidates the
    planner weighed and its predictions of the agents. ``every`` keeps one frame in ``every`` steps."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scn = log.scenario
    ego = log.ego
    centers = ego.center(log.vehicle)
    corners = ego.corners(log.vehicle)
    expert = log.expert().center(log.vehicle)
    frames: list[Any] = []
    fig, ax = plt.subplots(figsize=(6, 6), dpi=90)
    for k in range(0, log.num_steps, every):
        ax.clear()
        c = centers[k]
        draw_map(ax, scn, scn.current_step + k, c, extent)
        a = log.agents
        rows = np.flatnonzero(a.valid[:, k])
        boxes = box_corners(a.x[rows, k], a.y[rows, k], a.heading[rows, k], a.length[rows, k], a.width[rows, k])
        for r, b in zip(rows, boxes):
            ax.add_patch(MplPolygon(b, closed=True, facecolor=AGENT_COLORS[AgentType(int(a.types[r]))],
                                    edgecolor="k", lw=0.4, alpha=0.85, zorder=4))
        ax.plot(expert[:, 0], expert[:, 1], color="#555555", lw=0.8, ls=":", zorder=3, label="expert (log)")
        ax.plot(centers[: k + 1, 0], centers[: k + 1, 1], color=EGO_COLOR, lw=1.5, zorder=3, label="ego driven")
        if k < len(plans):
            _draw_plan(ax, plans[k], log.vehicle.rear_axle_to_center)
        ax.add_patch(MplPolygon(corners[k], closed=True, facecolor=EGO_COLOR, edgecolor="k", lw=0.8, zorder=6))
        ax.set_xlim(c[0] - extent, c[0] + extent)
        ax.set_ylim(c[1] - extent, c[1] + extent)
        ax.set_aspect("equal")
        draw_scale_bar(ax)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(loc="upper right", fontsize=6)
        ax.set_title(f"{title or scn.id}\n{log.planner} {log.mode}  t={log.timestamps[k]:.1f} s  "
                     f"v={ego.speed[k]:.1f} m/s", fontsize=8)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())  # type: ignore[attr-defined]
    plt.close(fig)
    if path.suffix == ".mp4":
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    else:
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    return path
