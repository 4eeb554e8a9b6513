"""What every node on the world's bus listens to: the latched route and the world frames.

``WorldListener`` owns the route inbox (episodes and SHUTDOWN) and the ego-state, objects and
traffic-light inboxes, pairs the frames of one iteration of the current episode
(``InputAssembler``) and tells when the node should exit: on SHUTDOWN, when a world it heard has
been silent for ``world_timeout_s``, when its parent process is gone, or on the node's own stop.
The planner node and the LLM node are both built on it.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from diffplan.deploy import messages as msg
from diffplan.deploy.dds import LATCHED_QOS, Bus, Inbox
from diffplan.planning.interface import PlannerInput


class InputAssembler:
    """Pairs the ego state, objects and lights of one iteration of the current episode."""

    keep = 8  #: iterations kept per stream while waiting for the other two

    def __init__(self) -> None:
        self.episode = -1
        self._frames: dict[str, dict[int, Any]] = {"ego": {}, "objects": {}, "lights": {}}

    def reset(self, episode: int) -> None:
        self.episode = episode
        for d in self._frames.values():
            d.clear()

    def add(self, kind: str, frame: msg.EgoFrame | msg.ObjectsFrame | msg.LightsFrame,
            topic: str) -> msg.MessageRejected | None:
        """Keep a frame, or say why it is dropped (other episode, or older than one already held)."""
        frames = self._frames[kind]
        if frame.episode != self.episode:
            return msg.MessageRejected(topic, "episode", frame.episode, f"the current episode is {self.episode}",
                                       msg.Reason.OTHER_EPISODE)
        if frames and frame.iteration < max(frames):
            return msg.MessageRejected(topic, "iteration", frame.iteration,
                                       f"older than iteration {max(frames)} already received",
                                       msg.Reason.OUT_OF_ORDER)
        frames[frame.iteration] = frame  # the same iteration again (the world waiting at t = 0) replaces it
        while len(frames) > self.keep:
            frames.pop(min(frames))
        return None

    def newest(self) -> tuple[PlannerInput, msg.EgoFrame] | None:
        """The planner input of the newest complete iteration, with its ego frame."""
        common = set(self._frames["ego"]) & set(self._frames["objects"]) & set(self._frames["lights"])
        if not common:
            return None
        k = max(common)
        ego: msg.EgoFrame = self._frames["ego"][k]
        inp = PlannerInput(iteration=k, time_s=ego.time_s, ego_history=ego.ego,
                           agents=self._frames["objects"][k].agents, traffic_lights=self._frames["lights"][k].lights)
        return inp, ego


class WorldListener:
    """The route and world inboxes of one node, the current episode and the exit rules."""

    def __init__(self, bus: Bus) -> None:
        self.cfg = bus.cfg
        late = self.cfg.late_message_s
        self.route_in = bus.inbox("route", msg.RouteMsg, msg.decode_route, qos=LATCHED_QOS)
        self.world_in: dict[str, Inbox[Any]] = {
            "ego": bus.inbox("ego_state", msg.EgoStateMsg, msg.decode_ego_state, max_age_s=late),
            "objects": bus.inbox("objects", msg.ObjectsMsg, msg.decode_objects, max_age_s=late),
            "lights": bus.inbox("traffic_lights", msg.TrafficLightsMsg, msg.decode_traffic_lights, max_age_s=late),
        }
        self.inputs = InputAssembler()
        self.route: msg.RouteInfo | None = None
        self.shutdown = False
        self._heard_ns: int | None = None
        self._parent = os.getppid()

    def drain(self, on_episode: Callable[[msg.RouteInfo], None]) -> None:
        """Take every new route and world message. A new episode becomes the current one (its
        frames start anew) and is handed to ``on_episode``; SHUTDOWN marks the node for exit."""
        for info in self.route_in.poll():
            self._heard_ns = time.time_ns()
            if info.status == msg.RouteStatus.SHUTDOWN:
                self.shutdown = True
            elif self.route is None or info.episode != self.route.episode:
                self.route = info
                self.inputs.reset(info.episode)
                on_episode(info)
        for kind, inbox in self.world_in.items():
            for frame in inbox.poll():
                self._heard_ns = time.time_ns()
                why = self.inputs.add(kind, frame, inbox.topic)
                if why is not None:
                    inbox.reject(why)

    def world_gone(self) -> bool:
        """A world this node heard has been silent for ``world_timeout_s``."""
        return self._heard_ns is not None and (time.time_ns() - self._heard_ns) / 1e9 > self.cfg.world_timeout_s

    def exit_reason(self, stop: Callable[[], bool]) -> str | None:
        """Why the node should exit now, or None to go on."""
        if self.shutdown:
            return "SHUTDOWN from the world"
        if stop():
            return "stop requested"
        if self.world_gone():
            return "world silent"
        if os.getppid() != self._parent:
            return "parent process gone"
        return None

    def rejected(self, *extra: Inbox[Any]) -> Counter[str]:
        """Messages refused so far by reason, over the route, world and ``extra`` inboxes."""
        total: Counter[str] = Counter()
        for inbox in [self.route_in, *extra, *self.world_in.values()]:
            total += inbox.rejected
        return total
