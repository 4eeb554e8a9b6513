"""What the deployment nodes share: rates, deadlines, message limits, topic names, and the
reference by which a node finds a scenario.

One frozen :class:`DeployConfig` travels to every node process as JSON (``to_json`` /
``from_json``). Maps are large, so the world never sends one: it sends a :class:`ScenarioRef`
(data paths, format, scenario id) and each node loads the same scenario locally through a
:class:`ScenarioLibrary`.

Network exposure (``dds.loopback_config``): the middleware uses only the ``lo`` interface, no
multicast, and discovery peers at 127.0.0.1 only, so no packet leaves the host; but Cyclone DDS
11.0.1 binds its *receive* sockets (discovery and data unicast, 7400 + 250 x domain + 10/11 + 2 x
participant index) to 0.0.0.0 whatever the configuration, so they accept datagrams sent to any
address of the host; only its transmit socket is bound to 127.0.0.1. In its source
(``src/core/ddsi/src/ddsi_udp.c``, ``ddsi_udp_create_conn``) ``DDSI_TRAN_QOS_RECV_UC`` and
``RECV_MC`` set ``bind_to_any``; no option of 11.0.1 changes it (``NetworkInterface address=``,
``ManySocketsMode`` do not; ``ExternalNetworkAddress`` is refused with only loopback;
``Internal/BindUnicastToInterfaceAddr`` existed in February-March 2020 only). Upstream:
eclipse-cyclonedds/cyclonedds issues #1923 ("Why UDP multicast and unicast socket are bound to
INADDR_ANY") and #2090 ("Binding to INADDR_ANY even when configured for loopback"), both open;
master after 11.0.1 (commit 913e3ef) binds per interface only when more than one is selected.
Keep the host firewalled where that matters; ``tests/test_listeners.py`` marks it as an expected
failure.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from diffplan.errors import DataError
from diffplan.scenario.datatypes import Scenario

#: topic names below the ``rt/`` prefix and the namespace (ROS 2's rmw_cyclonedds maps a ROS topic
#: ``/ns/diffplan/world/ego_state`` to the DDS topic ``rt/ns/diffplan/world/ego_state``)
TOPICS: Mapping[str, str] = {
    "ego_state": "diffplan/world/ego_state",
    "objects": "diffplan/world/objects",
    "traffic_lights": "diffplan/world/traffic_lights",
    "route": "diffplan/world/route",
    "trajectory": "diffplan/planner/trajectory",
    "planner_status": "diffplan/planner/status",
    "semantic_feature": "diffplan/llm/semantic_feature",
    "remote_init": "diffplan/remote/init",
    "remote_step": "diffplan/remote/step",
    "remote_control": "diffplan/remote/control",
    "remote_reply": "diffplan/remote/reply",
}
_NAMESPACE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")


@dataclass(frozen=True)
class Limits:
    """Largest arrays a node accepts; a bigger message is rejected as oversized."""

    max_agents: int = 512
    max_history_steps: int = 64
    max_trajectory_poses: int = 400
    max_light_lanes: int = 4096
    max_route_lanes: int = 4096
    max_lanes: int = 20000
    max_polyline_points: int = 20000
    max_polygons: int = 10000
    max_string_chars: int = 1024
    max_data_paths: int = 16


@dataclass(frozen=True)
class DeployConfig:
    """Rates, deadlines and limits of the SIL deployment.

    ``namespace`` isolates concurrent runs on one machine (a ROS 2 namespace in the topic names).
    ``stale_trajectory_s``: the world counts a held trajectory older than this as stale, but still
    tracks it from the current time on. ``late_message_s``: a message whose stamp is older than this
    when it arrives is dropped as late. ``feature_max_age_s``: an older semantic feature is not used
    (the longest LLM reuse is 29 frames, 2.9 s). ``world_timeout_s``: planner and LLM nodes exit
    when they hear nothing from a world they heard before for this long. ``planner_warmup``: the
    planner node plans once from the scenario's state at t = 0 before it reports ready, so that an
    episode's first plan does not pay for the planner's first call in the process (a learned
    planner's takes 150-350 ms on two cores, over the 0.2 s deadline).
    """

    domain_id: int = 0
    namespace: str = ""
    world_hz: float = 10.0
    planner_hz: float = 5.0
    planner_deadline_s: float = 0.2
    stale_trajectory_s: float = 0.5
    late_message_s: float = 1.0
    feature_max_age_s: float = 3.5
    startup_timeout_s: float = 120.0
    world_timeout_s: float = 5.0
    reply_timeout_s: float = 10.0
    fallback_decel: float = 3.0
    max_message_bytes: int = 16 * 2**20
    planner_warmup: bool = True
    limits: Limits = field(default_factory=Limits)

    def __post_init__(self) -> None:
        src = "<deploy config>"
        if not 0 <= self.domain_id <= 232:
            raise DataError(src, "domain_id", self.domain_id, "DDS domain ids run from 0 to 232")
        if self.namespace and not _NAMESPACE.match(self.namespace):
            raise DataError(src, "namespace", self.namespace, "letters, digits, '_' and '/' between names")
        for name in ("world_hz", "planner_hz", "planner_deadline_s", "stale_trajectory_s", "late_message_s",
                     "feature_max_age_s", "startup_timeout_s", "world_timeout_s", "reply_timeout_s",
                     "fallback_decel"):
            if not getattr(self, name) > 0:
                raise DataError(src, name, getattr(self, name), "must be positive")
        if not isinstance(self.planner_warmup, bool):
            raise DataError(src, "planner_warmup", self.planner_warmup, "must be true or false")
        if self.max_message_bytes < 2**16:
            raise DataError(src, "max_message_bytes", self.max_message_bytes, "must be at least 64 KiB")

    def topic(self, key: str) -> str:
        """The DDS topic name of ``key`` (one of TOPICS)."""
        parts = ["rt", self.namespace, TOPICS[key]] if self.namespace else ["rt", TOPICS[key]]
        return "/".join(parts)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @staticmethod
    def from_json(text: str, source: str = "<deploy config>") -> DeployConfig:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataError(source, "json", text[:40], f"not JSON: {exc}") from None
        if not isinstance(data, dict):
            raise DataError(source, "json", type(data).__name__, "expected an object")
        limits = _known(data.pop("limits", {}), Limits, source)
        return DeployConfig(**_known(data, DeployConfig, source), limits=Limits(**limits))


def _known(data: object, cls: type, source: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise DataError(source, cls.__name__, type(data).__name__, "expected an object")
    names = {f.name for f in fields(cls)}
    for key in data:
        if key not in names:
            raise DataError(source, key, data[key], f"unknown {cls.__name__} key")
    return dict(data)


@dataclass(frozen=True)
class ScenarioRef:
    """Where a scenario lives: its id within the data paths (dataset roots, recordings, or one
    native ``.npz`` scenario archive), read with format ``fmt`` (None: detected)."""

    scenario_id: str
    data: tuple[str, ...]
    fmt: str | None = None


class ScenarioLibrary:
    """Scenarios by reference. A scenario is cut from its recording on request (only the windows
    that can carry its id are tried), exactly as ``extract_scenarios`` cuts it; recordings and
    scenarios are cached per process."""

    def __init__(self) -> None:
        self._scenarios: dict[tuple[tuple[str, ...], str | None, str], Scenario] = {}
        self._logs: dict[tuple[str, str | None], list[Scenario]] = {}
        self._windows: dict[int, list[tuple[str, int]]] = {}  # by id() of a cached log

    def add(self, data: Sequence[str], fmt: str | None, scenarios: Sequence[Scenario]) -> None:
        """Register scenarios already in memory under their data reference."""
        for s in scenarios:
            self._scenarios[(tuple(data), fmt, s.id)] = s

    def get(self, ref: ScenarioRef) -> Scenario:
        key = (ref.data, ref.fmt, ref.scenario_id)
        if key not in self._scenarios:
            found = self._find(ref)
            if found is None:
                raise DataError(", ".join(ref.data), "scenario", ref.scenario_id,
                                "no closed-loop scenario with this id in the data (list them with `diffplan data "
                                "inspect`)")
            self._scenarios[key] = found
        return self._scenarios[key]

    def _recordings(self, path: str, fmt: str | None) -> list[Scenario]:
        from diffplan.scenario.io import load_scenario
        from diffplan.scenario.loaders import find_recordings, get_loader
        from diffplan.scenario.loaders.sumo import LOG_NAME

        if (path, fmt) not in self._logs:
            p = Path(path)
            if p.suffix == ".npz" and p.name != LOG_NAME:  # one native scenario archive
                self._logs[(path, fmt)] = [load_scenario(p)]
            else:
                self._logs[(path, fmt)] = [get_loader(name).load_recording(rec) for name, rec in
                                           find_recordings(p, fmt)]
        return self._logs[(path, fmt)]

    def _find(self, ref: ScenarioRef) -> Scenario | None:
        from diffplan.scenario.extraction import cut_window, ego_windows

        for path in ref.data:
            for log in self._recordings(path, ref.fmt):
                if log.id == ref.scenario_id and log.ego_id is not None and log.current_step > 0:
                    return log  # an archived closed-loop scenario
                if id(log) not in self._windows:
                    self._windows[id(log)] = ego_windows(log)
                for ego_id, start in self._windows[id(log)]:
                    if not ref.scenario_id.endswith(f"-{start:05d}"):  # ids end with the window start
                        continue
                    scn = cut_window(log, ego_id, start)
                    if scn is not None and scn.id == ref.scenario_id:
                        return scn
        return None
