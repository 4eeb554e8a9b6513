"""Eclipse Cyclone DDS on the loopback interface (its receive sockets still bind 0.0.0.0, an
upstream limit: see deploy/config.py): one participant per node, writers and readers with
explicit QoS, and receive-side validation that logs and drops bad messages instead of raising.

The domain is created from a generated configuration (written to a private temporary folder,
read once, removed): only the ``lo`` interface, no multicast, unicast discovery to 127.0.0.1
only. Cyclone DDS with no configuration would use the first external interface with multicast;
nothing here ever does that. ``Internal/MaxSampleSize`` makes Cyclone itself drop any sample above
``DeployConfig.max_message_bytes`` in either direction, before Python sees it.

Entities live as long as their process: Cyclone's Python binding keeps every entity in a
class-level registry, and nodes create their participant once.
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

from cyclonedds.core import DDSException, InstanceState, Policy, Qos, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.internal import InvalidSample
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from diffplan.deploy.config import DeployConfig, Limits
from diffplan.deploy.messages import Admission, MessageRejected, MsgMeta, Reason

log = logging.getLogger("diffplan.deploy")

#: world state and plans: reliable, a short history (the newest matters), nothing for late joiners
STREAM_QOS = Qos(Policy.Reliability.Reliable(duration(milliseconds=50)), Policy.History.KeepLast(8),
                 Policy.Durability.Volatile)
#: the current route: a node that (re)starts mid-run receives the last one at once
LATCHED_QOS = Qos(Policy.Reliability.Reliable(duration(milliseconds=200)), Policy.History.KeepLast(1),
                  Policy.Durability.TransientLocal)
#: remote-planner requests and replies: reliable, deep enough never to overwrite an unanswered one
REQUEST_QOS = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(64),
                  Policy.Durability.Volatile)

_CONFIG = """<?xml version="1.0" encoding="UTF-8"?>
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain Id="any">
    <General>
      <Interfaces><NetworkInterface name="lo"/></Interfaces>
      <AllowMulticast>false</AllowMulticast>
    </General>
    <Discovery>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>{max_participants}</MaxAutoParticipantIndex>
      <Peers><Peer address="127.0.0.1"/></Peers>
    </Discovery>
    <Internal><MaxSampleSize>{max_bytes}B</MaxSampleSize></Internal>
  </Domain>
</CycloneDDS>
"""
_domains: dict[int, tuple[Domain, str]] = {}


def loopback_config(cfg: DeployConfig, max_participants: int = 60) -> str:
    """The Cyclone DDS XML of every diffplan participant (room for ``max_participants`` on the host)."""
    return _CONFIG.format(max_participants=max_participants, max_bytes=cfg.max_message_bytes)


def _ensure_domain(cfg: DeployConfig) -> None:
    """Create this process's domain from the loopback configuration (once per domain id)."""
    xml = loopback_config(cfg)
    if cfg.domain_id in _domains:
        if _domains[cfg.domain_id][1] != xml:
            raise RuntimeError(f"DDS domain {cfg.domain_id} already exists in this process with another configuration")
        return
    folder = tempfile.mkdtemp(prefix="diffplan-dds-")  # mode 0700: nobody else can swap the file
    try:
        path = Path(folder) / "cyclonedds.xml"
        path.write_text(xml)
        os.chmod(path, 0o600)
        _domains[cfg.domain_id] = (Domain(cfg.domain_id, path.as_uri()), xml)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


class HasMeta(Protocol):
    @property
    def meta(self) -> MsgMeta: ...


M = TypeVar("M")
T = TypeVar("T", bound=HasMeta)


class Outbox(Generic[M]):
    """A writer with its own random session id and a sequence number per message."""

    def __init__(self, writer: DataWriter[Any], topic: str) -> None:
        self._writer = writer
        self.topic = topic
        self.session = secrets.randbits(32) or 1
        self._seq = 0
        self.failed_writes = 0

    def next_meta(self, stamp_ns: int | None = None) -> MsgMeta:
        """Header data of the next message: now (or ``stamp_ns``), this session, seq + 1."""
        self._seq += 1
        return MsgMeta(time.time_ns() if stamp_ns is None else stamp_ns, self.session, self._seq)

    def write(self, msg: M) -> bool:
        """Publish; False (logged) when the middleware refuses the sample, e.g. above the size cap."""
        try:
            self._writer.write(msg)
        except DDSException as exc:
            self.failed_writes += 1
            log.error("could not publish on %s: %s", self.topic, exc)
            return False
        return True

    def matched(self) -> int:
        """How many readers currently receive this writer's messages."""
        return int(self._writer.get_publication_matched_status().current_count)

    def flush(self, timeout_s: float) -> bool:
        """Wait until every matched reliable reader has acknowledged what was written."""
        try:
            return bool(self._writer.wait_for_acks(duration(seconds=timeout_s)))
        except Exception:  # cyclonedds 11.0.1 raises AttributeError instead of returning False on timeout
            return False

    def wait_matched(self, timeout_s: float, count: int = 1) -> bool:
        end = time.monotonic() + timeout_s
        while self.matched() < count:
            if time.monotonic() > end:
                return False
            time.sleep(0.01)
        return True


class Inbox(Generic[T]):
    """A reader that decodes, validates and admits each sample; rejects are counted by reason and
    logged (the first few of each reason, then every 100th), never raised."""

    log_first = 5

    def __init__(self, reader: DataReader[Any], topic: str, decode: Callable[[Any], T],
                 admission: Admission | None) -> None:
        self._reader = reader
        self.topic = topic
        self._decode = decode
        self.admission = admission
        self.accepted = 0
        self.rejected: Counter[str] = Counter()

    def matched(self) -> int:
        """How many writers this reader currently receives from."""
        return int(self._reader.get_subscription_matched_status().current_count)

    def poll(self, limit: int = 256) -> list[T]:
        """Every sample received since the last poll (at most ``limit``) that passes validation."""
        out: list[T] = []
        for _ in range(limit):
            try:
                samples = self._reader.take(N=1)
            except Exception as exc:  # the CDR decoder raises many kinds on garbage; the sample is consumed
                self.reject(MessageRejected(self.topic, "payload", type(exc).__name__, "cannot be decoded",
                                            Reason.UNDECODABLE))
                continue
            if not samples:
                break
            if isinstance(samples[0], InvalidSample):  # instance state change (a writer left), no data
                continue
            try:
                item = self._decode(samples[0])
                if self.admission is not None:
                    self.admission.admit(item.meta)
            except MessageRejected as exc:
                self.reject(exc)
                continue
            self.accepted += 1
            out.append(item)
        return out

    def reject(self, exc: MessageRejected) -> None:
        """Count and log a dropped message (also for rejections decided by the node)."""
        n = self.rejected[exc.category.value] = self.rejected[exc.category.value] + 1
        if n <= self.log_first or n % 100 == 0:
            log.warning("rejected %s message #%d: %s", exc.category.value, n, exc)


class Bus:
    """One node's connection to the middleware: a participant on the loopback-only domain."""

    def __init__(self, cfg: DeployConfig) -> None:
        _ensure_domain(cfg)
        self.cfg = cfg
        self.participant = DomainParticipant(cfg.domain_id)
        self._topics: dict[str, Topic[Any]] = {}
        self._waitset = WaitSet(self.participant)

    @property
    def limits(self) -> Limits:
        return self.cfg.limits

    def _topic(self, key: str, msg_type: type) -> tuple[str, Topic[Any]]:
        name = self.cfg.topic(key)
        if name not in self._topics:
            self._topics[name] = Topic(self.participant, name, msg_type)
        return name, self._topics[name]

    def outbox(self, key: str, msg_type: type, qos: Qos = STREAM_QOS) -> Outbox[Any]:
        name, topic = self._topic(key, msg_type)
        return Outbox(DataWriter(self.participant, topic, qos), name)

    def inbox(self, key: str, msg_type: type, decode: Callable[[Any, str, Limits], T], qos: Qos = STREAM_QOS,
              max_age_s: float | None = None, admit: bool = True) -> Inbox[T]:
        """A validated reader of ``key``; ``max_age_s`` drops messages stamped longer ago."""
        name, topic = self._topic(key, msg_type)
        reader = DataReader(self.participant, topic, qos)
        self._waitset.attach(ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any))
        limits = self.cfg.limits
        return Inbox(reader, name, lambda m: decode(m, name, limits),
                     Admission(name, max_age_s) if admit else None)

    def wait(self, timeout_s: float) -> bool:
        """Block until any inbox has data or ``timeout_s`` passes; True if data arrived."""
        if timeout_s <= 0:
            return False
        return bool(self._waitset.wait(duration(seconds=timeout_s)) > 0)
