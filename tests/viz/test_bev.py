"""BEV pictures: lights drawn on their stop lines (not along the lane), a scale bar, and a step's
plan, candidates and predictions in the rollout animation."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import matplotlib.colors as mcolors
import numpy as np

from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.runner import evaluate_scenario
from diffplan.scenario.datatypes import LightState
from diffplan.sim.simulator import SimConfig
from diffplan.viz.animate import PLAN_COLOR, animate_log
from diffplan.viz.bev import LIGHT_COLORS, render_scenario
from tests.scenes import road_scenario


def test_a_red_light_is_a_bar_across_its_lanes_entry_and_the_picture_has_a_scale_bar() -> None:
    scn = road_scenario([(0, 0, 0, 10.0)], lights={"L0_0": LightState.RED})
    fig = render_scenario(scn)
    ax = fig.axes[0]
    lane = scn.map.lanes["L0_0"]
    red = [line for line in ax.lines if mcolors.same_color(line.get_color(), LIGHT_COLORS[LightState.RED])]
    assert len(red) == 1  # one bar, not the lane's centreline
    np.testing.assert_allclose(red[0].get_xydata(), np.stack([lane.left_boundary[0], lane.right_boundary[0]]))
    texts = [t.get_text() for a in ax.artists for t in a.findobj(lambda o: hasattr(o, "get_text"))]
    assert "10 m" in texts


def test_the_animation_draws_each_steps_plan(tmp_path: Path) -> None:
    scn = road_scenario([(0, 0, 0, 10.0), (40, 0, 0, 6.0)], steps=40)
    _, run = evaluate_scenario(scn, PlannerSpec("pdm-closed"), SimConfig())
    frames = {}
    for name, plans in (("with", run.plans), ("without", ())):
        path = animate_log(run.log, tmp_path / f"{name}.gif", every=10, plans=plans)
        frames[name] = np.asarray(imageio.mimread(path)[1])[..., :3].astype(int)
    blue = np.array(mcolors.to_rgb(PLAN_COLOR)) * 255
    near = lambda img: int((np.abs(img - blue).max(axis=-1) < 30).sum())  # noqa: E731
    assert near(frames["with"]) > 50 and near(frames["without"]) == 0
