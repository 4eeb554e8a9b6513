"""Reactive IDM agents: the paths they follow and the boxes they show."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from diffplan.geometry import box_corners
from diffplan.sim.reactive import MIN_SPACING_M, ReactiveWorld
from diffplan.sim.simulator import SimConfig, run_scenario
from tests.scenes import road_scenario
from tests.sim.test_simulator import StandStill


def waiting_then_driving(seed: int = 0, wait_steps: int = 80):
    """Ego standing in lane 0; agent a1 waits in lane 1 (y = 3.5) with its position jittering by
    up to 8 cm each way (tracking noise) and its logged heading 0, then drives off at 1 m/s^2."""
    scn = road_scenario([(20.0, 0.0, 0.0, 0.0), (30.0, 3.5, 0.0, 0.0)])
    tr = scn.tracks
    rng = np.random.default_rng(seed)
    n = tr.x.shape[1]
    t = np.clip(np.arange(n) - wait_steps, 0, None) * 0.1
    x, y = tr.x.copy(), tr.y.copy()
    x[1] = 30.0 + 0.5 * t**2 + np.where(t == 0, rng.uniform(-0.08, 0.08, n), 0.0)
    y[1] = 3.5 + np.where(t == 0, rng.uniform(-0.08, 0.08, n), 0.0)
    vx = tr.vx.copy()
    vx[1] = t
    return replace(scn, tracks=replace(tr, x=x, y=y, vx=vx))


def test_a_waiting_vehicles_jitter_neither_turns_its_box_nor_bends_its_path() -> None:
    scn = waiting_then_driving()
    world = ReactiveWorld(scn)
    (path,) = world.paths
    np.testing.assert_allclose(path.xy[0], [scn.tracks.x[1, scn.current_step], scn.tracks.y[1, scn.current_step]])
    assert (np.diff(path.s) >= MIN_SPACING_M - 1e-9).all()  # the jitter left no points
    assert np.abs(path.heading).max() < 1e-9  # the logged heading, not the jitter's direction
    run = run_scenario(scn, StandStill(), SimConfig(mode="reactive"))
    a = run.log.agents  # every agent but the ego: a1 is row 0
    assert a.valid[0].all()
    assert np.abs(a.heading[0]).max() < 0.02
    # the box stays inside lane 1 (y >= 1.75): it never reaches into the ego's lane
    corners = box_corners(a.x[0], a.y[0], a.heading[0], a.length[0], a.width[0])
    assert corners[..., 1].min() > 1.75


def test_the_heading_follows_the_logged_heading_along_a_curve() -> None:
    # a vehicle driving a quarter circle of radius 30 m at 8 m/s, heading tangent to the circle
    scn = road_scenario([(20.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 8.0)])
    tr = scn.tracks
    n = tr.x.shape[1]
    phi = np.arange(n) * 0.1 * 8.0 / 30.0
    x, y, h = tr.x.copy(), tr.y.copy(), tr.heading.copy()
    x[1], y[1], h[1] = 100.0 + 30.0 * np.sin(phi), 50.0 - 30.0 * np.cos(phi), phi
    world = ReactiveWorld(replace(scn, tracks=replace(tr, x=x, y=y, heading=h)))
    (path,) = world.paths
    for s in (0.0, 5.3, 17.9, 31.0):
        pose = path.pose(s)
        expected = np.arctan2(pose[0] - 100.0, 50.0 - pose[1])  # the tangent direction at that point
        assert abs(pose[2] - expected) < 0.02


def test_the_ego_starts_with_the_bicycles_yaw_rate_not_the_logs_heading_noise() -> None:
    # a logged ego standing still whose heading jumps by 0.05 rad for one step just after the start
    # (tracker noise): the log's finite-difference yaw rate there is 0.25 rad/s, which a bicycle
    # cannot have at 0 m/s
    from diffplan.metrics import compute_metrics
    from diffplan.sim.simulator import SimWorld

    scn = road_scenario([(20.0, 0.0, 0.0, 0.0)])
    tr = scn.tracks
    h = tr.heading.copy()
    h[0, scn.current_step + 1] = 0.05
    scn = replace(scn, tracks=replace(tr, heading=h))
    state = SimWorld(scn).initial_state()
    assert abs(float(state.ego.yaw_rate[0])) < 1e-9
    run = run_scenario(scn, StandStill())
    assert compute_metrics(run.log, ("ego_is_comfortable",))["ego_is_comfortable"].score == 1.0
