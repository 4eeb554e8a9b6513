"""Reading an MCAP file back with the ``mcap`` reader, as a test needs it: every message per topic."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory


class JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        return (lambda data: json.loads(data)) if message_encoding == "json" else None


@dataclass(frozen=True)
class Read:
    """One decoded message: its schema (name, encoding), its log time (ns) and its content."""

    schema: str
    schema_encoding: str
    log_time: int
    message: Any


@dataclass(frozen=True)
class McapFile:
    topics: dict[str, list[Read]]  #: in file order
    file_order: list[tuple[str, int]]  #: (topic, log time) of every message as stored
    metadata: dict[str, dict[str, str]]
    message_counts: dict[str, int]  #: from the summary's statistics


def read_mcap(path: Path) -> McapFile:
    topics: dict[str, list[Read]] = defaultdict(list)
    order = []
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True,
                             decoder_factories=[ProtobufDecoderFactory(), JsonDecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema is not None, channel.topic
            topics[channel.topic].append(Read(schema.name, schema.encoding, message.log_time, decoded))
            order.append((channel.topic, message.log_time))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    return McapFile(dict(topics), order, metadata, counts)
