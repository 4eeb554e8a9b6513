"""Bird's-eye-view pictures of scenarios and closed-loop rollouts (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import shapely
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as MplPolygon
from numpy.typing import NDArray

from diffplan.geometry import box_corners
from diffplan.scenario.datatypes import AgentType, LightState, Scenario

LIGHT_COLORS = {LightState.GREEN: "#2ca02c", LightState.YELLOW: "#ffbf00", LightState.RED: "#d62728"}
AGENT_COLORS = {AgentType.VEHICLE: "#4c72b0", AgentType.PEDESTRIAN: "#dd8452",
                AgentType.CYCLIST: "#8172b3", AgentType.STATIC: "#7f7f7f"}
EGO_COLOR = "#c44e52"


def _fill(ax: Axes, geom: shapely.Geometry, **kw: object) -> None:
    polys = list(geom.geoms) if hasattr(geom, "geoms") else [geom]
    for p in polys:
        if isinstance(p, shapely.Polygon) and not p.is_empty:
            ax.add_patch(MplPolygon(np.asarray(p.exterior.coords), closed=True, **kw))


def draw_map(ax: Axes, scn: Scenario, step: int, center: NDArray[np.float64], extent: float) -> None:
    """Drivable area, lane boundaries and centrelines, crosswalks, light states and the route."""
    window = shapely.box(center[0] - extent, center[1] - extent, center[0] + extent, center[1] + extent)
    _fill(ax, scn.map.drivable_area.intersection(window), facecolor="#e6e6e6", edgecolor="none", zorder=0)
    for cw in scn.map.crosswalks:
        ax.add_patch(MplPolygon(cw, closed=True, facecolor="none", edgecolor="#999999", hatch="///",
                                lw=0.5, zorder=1))
    route = set(scn.route)
    for lid in scn.map.lanes_near(float(center[0]), float(center[1]), extent * 1.5):
        lane = scn.map.lanes[lid]
        for b in (lane.left_boundary, lane.right_boundary):
            ax.plot(b[:, 0], b[:, 1], color="#b0b0b0", lw=0.6, zorder=1)
        cl = lane.centerline
        if lid in route:
            ax.plot(cl[:, 0], cl[:, 1], color="#55a868", lw=2.5, alpha=0.5, zorder=2)
        else:
            ax.plot(cl[:, 0], cl[:, 1], color="#cccccc", lw=0.6, ls="--", zorder=1)
        if scn.traffic_lights.lane_ids and step < scn.traffic_lights.states.shape[1]:
            state = scn.traffic_lights.state_at(lid, step)
            if state in LIGHT_COLORS:  # on the stop line: across the lane's entry, not along its connector
                stop = np.stack([lane.left_boundary[0, :2], lane.right_boundary[0, :2]])
                ax.plot(stop[:, 0], stop[:, 1], color=LIGHT_COLORS[state], lw=3.0, solid_capstyle="butt", zorder=5)


def draw_scale_bar(ax: Axes, metres: float = 10.0) -> None:
    """A ``metres`` scale bar in the lower left corner of a BEV axes (equal aspect, in metres)."""
    from matplotlib.offsetbox import AnchoredOffsetbox, AuxTransformBox, HPacker, TextArea
    from matplotlib.patches import Rectangle

    bar = AuxTransformBox(ax.transData)
    bar.add_artist(Rectangle((0, 0), metres, 0, edgecolor="k", facecolor="none", lw=2))
    box = HPacker(children=[bar, TextArea(f"{metres:g} m", textprops={"fontsize": 7})], align="center", pad=0,
                  sep=4)
    ax.add_artist(AnchoredOffsetbox(loc="lower left", child=box, pad=0.4, frameon=False, borderpad=0.5))


def draw_agents(ax: Axes, scn: Scenario, step: int, ego_box: NDArray[np.float64] | None = None,
                hide_ego_track: bool = False) -> list[object]:
    """Agent boxes with a heading tick at ``step``; returns the artists (for animation)."""
    tr = scn.tracks
    artists: list[object] = []
    rows = np.flatnonzero(tr.valid[:, step])
    corners = box_corners(tr.x[rows, step], tr.y[rows, step], tr.heading[rows, step],
                          tr.length[rows, step], tr.width[rows, step])
    ego_row = scn.ego_index if scn.ego_id is not None else -1
    for r, c in zip(rows, corners):
        if r == ego_row and (hide_ego_track or ego_box is not None):
            continue
        color = EGO_COLOR if r == ego_row else AGENT_COLORS[AgentType(int(tr.types[r]))]
        artists.append(ax.add_patch(MplPolygon(c, closed=True, facecolor=color, edgecolor="k", lw=0.5,
                                               alpha=0.85, zorder=4)))
        front = (c[0] + c[3]) / 2
        mid = c.mean(axis=0)
        artists += ax.plot([mid[0], front[0]], [mid[1], front[1]], color="k", lw=0.7, zorder=5)
    if ego_box is not None:
        artists.append(ax.add_patch(MplPolygon(ego_box, closed=True, facecolor=EGO_COLOR, edgecolor="k",
                                               lw=0.8, zorder=6)))
        front = (ego_box[0] + ego_box[3]) / 2
        mid = ego_box.mean(axis=0)
        artists += ax.plot([mid[0], front[0]], [mid[1], front[1]], color="k", lw=1.0, zorder=7)
    return artists


def render_scenario(scn: Scenario, step: int | None = None, extent: float = 50.0,
                    title: str | None = None) -> Figure:
    """One BEV frame centred on the ego (or the map centre for an ego-less log)."""
    step = scn.current_step if step is None else step
    if scn.ego_id is not None:
        r = scn.ego_index
        center = np.array([scn.tracks.x[r, step], scn.tracks.y[r, step]])
    else:
        b = scn.map.drivable_area.bounds
        center = np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])
        extent = max(extent, (b[2] - b[0]) / 2, (b[3] - b[1]) / 2)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    draw_map(ax, scn, step, center, extent)
    draw_agents(ax, scn, step)
    if scn.ego_id is not None:
        r = scn.ego_index
        fut = slice(step, scn.num_steps)
        ok = scn.tracks.valid[r, fut]
        ax.plot(scn.tracks.x[r, fut][ok], scn.tracks.y[r, fut][ok], color=EGO_COLOR, lw=1.0, ls=":", zorder=3,
                label="logged ego future")
        ax.legend(loc="upper right", fontsize=7)
    ax.set_xlim(center[0] - extent, center[0] + extent)
    ax.set_ylim(center[1] - extent, center[1] + extent)
    ax.set_aspect("equal")
    draw_scale_bar(ax)
    ax.set_title(title or f"{scn.id}  t={scn.timestamps[step] - scn.timestamps[0]:.1f} s"
                 + (f"  [{scn.metadata.scenario_type}]" if scn.metadata.scenario_type else ""), fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
