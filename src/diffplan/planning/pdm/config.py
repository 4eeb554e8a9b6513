"""PDM-Closed's parameters: tuplan_garage's ``pdm_closed_planner.yaml`` plus the constants its
scorer, generator and emergency brake hard-code, in one place."""

from __future__ import annotations

from dataclasses import dataclass, field

from diffplan.sim.idm import IDMParams


@dataclass(frozen=True)
class PDMScorerConfig:
    """``pdm_scorer.py`` constants. There is no speed-limit term (PDM drops it)."""

    weight_progress: float = 5.0
    weight_ttc: float = 5.0
    weight_comfort: float = 2.0
    direction_compliance_m: float = 2.0  # oncoming-lane progress below this scores 1
    direction_violation_m: float = 6.0  # ... below this 0.5, else 0
    progress_threshold_m: float = 0.1  # best surviving progress below this: every survivor gets 1
    ttc_stopped_speed: float = 5e-3  # ego slower than this is ignored by the TTC check
    collision_stopped_speed: float = 5e-2  # nuPlan's "stopped" noise floor (ego and tracks)
    ttc_future_steps: tuple[int, ...] = (0, 3, 6, 9)  # constant-velocity ego projections (steps)
    static_collision_score: float = 0.5  # at-fault collision with a non-agent (agents score 0)
    # PDM skips red-light polygons when scoring (they only stop the IDM proposals); True scores an
    # entry into a red lane like an at-fault collision with a static object, as PLUTO's evaluator does.
    red_light_is_collision: bool = False
    # PDM marks a pose off-road when any corner lies outside every drivable polygon (no margin).
    drivable_area_tolerance_m: float = 0.0
    # Where the route centreline ends, the scenario's map is cut (highD, exiD and SinD windows; on
    # nuPlan the route runs past every horizon). None scores what lies past the end as PDM does: off
    # the road. A width w > 0 leaves points past the end's normal, at most w from the end's tangent
    # line, unjudged: neither off-road nor off the route. PDM-Closed keeps None (its IDM proposals
    # stop at the path end anyway); ``post=pdm`` uses it, because learned candidates do not stop
    # there and would all score 0 in the last seconds before the cut.
    open_route_end_width_m: float | None = None
    # ... until the ego (its box centre, along the centreline) comes this close to the end: from
    # there on the cut is judged as PDM does, so the ego stops on the map when it really gets there.
    open_route_end_until_m: float = 0.0

    def __post_init__(self) -> None:
        if self.open_route_end_width_m is not None and not self.open_route_end_width_m > 0:
            raise ValueError(f"open_route_end_width_m {self.open_route_end_width_m} must be > 0 (or None)")
        if not self.open_route_end_until_m >= 0:
            raise ValueError(f"open_route_end_until_m {self.open_route_end_until_m} must be >= 0")


@dataclass(frozen=True)
class EmergencyBrakeConfig:
    """``pdm_emergency_brake.py`` defaults (brake on time to at-fault collision)."""

    time_to_infraction_s: float = 2.0
    max_ego_speed: float = 5.0
    max_long_accel: float = 2.40
    min_long_accel: float = -4.05


@dataclass(frozen=True)
class PDMConfig:
    """``pdm_closed_planner.yaml``. ``idm.target_velocity`` is the fallback when the lane has no
    speed limit; each proposal targets ``fraction * limit``."""

    trajectory_steps: int = 80
    proposal_steps: int = 40
    dt: float = 0.1
    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    idm: IDMParams = IDMParams(target_velocity=15.0, min_gap=1.0, headway_time=1.5, accel_max=1.5, decel_max=3.0)
    acceleration_exponent: float = 10.0  # hard-coded in PDM's BatchIDMPolicy (nuPlan's IDM uses 4)
    lateral_offsets: tuple[float, ...] = (-1.0, 1.0)  # metres, positive to the left; centreline first
    map_radius: float = 50.0
    leading_agent_update_rate: int = 2  # leaders are searched every 2nd step (and at step 1)
    observation_sample_res: int = 2  # forecast occupancy every 2nd step
    max_vehicles: int = 50
    max_pedestrians: int = 25
    max_cyclists: int = 10
    max_static: int = 50
    scorer: PDMScorerConfig = field(default_factory=PDMScorerConfig)
    brake: EmergencyBrakeConfig = field(default_factory=EmergencyBrakeConfig)

    def __post_init__(self) -> None:
        if not 0 < self.proposal_steps <= self.trajectory_steps:
            raise ValueError(f"proposal_steps {self.proposal_steps} must be in (0, {self.trajectory_steps}]")
        if not self.speed_limit_fractions or min(self.speed_limit_fractions) <= 0:
            raise ValueError(f"speed_limit_fractions {self.speed_limit_fractions} must be positive")
        if self.leading_agent_update_rate < 1 or self.observation_sample_res < 1:
            raise ValueError("update and sample rates must be >= 1")

    @property
    def num_proposals(self) -> int:
        return (1 + len(self.lateral_offsets)) * len(self.speed_limit_fractions)

    @property
    def observation_steps(self) -> int:
        """Forecast horizon in steps: the trajectory, or the proposals plus 1 s for the TTC check."""
        return max(self.trajectory_steps, self.proposal_steps + round(1.0 / self.dt))
