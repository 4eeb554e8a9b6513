"""The result store: round trip, keys that follow the spec, and entries that are not trusted."""

from __future__ import annotations

import json
from pathlib import Path

from diffplan.experiments.store import ResultStore, digest, result_key, versions

SPEC = {"planner": "idm", "mode": "reactive", "model": None, "options": {}}
BENCH = {"inputs": [{"path": "/data/rec", "files": [["a.csv", 10, 1]]}], "scenario_ids": ["s1", "s2"]}
PAYLOAD = {"summary": {"score": 61.5}, "results": [{"scenario_id": "s1", "score": 0.615}]}


def test_round_trip_and_absent(tmp_path: Path) -> None:
    store = ResultStore(tmp_path)
    key = result_key(SPEC, BENCH)
    assert store.get(key) is None
    path = store.put(key, SPEC, ["components/M0", "components/M0"], PAYLOAD)
    assert path.parent.parent == tmp_path and path.name == f"{key}.json"
    entry = store.get(key)
    assert entry is not None and entry.payload == PAYLOAD and entry.spec == SPEC and entry.labels == ["components/M0"]
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temporary left


def test_key_follows_spec_benchmark_and_versions() -> None:
    key = result_key(SPEC, BENCH)
    assert key == result_key(dict(reversed(list(SPEC.items()))), BENCH)  # key order does not matter
    assert key != result_key({**SPEC, "mode": "nonreactive"}, BENCH)
    assert key != result_key(SPEC, {**BENCH, "scenario_ids": ["s1"]})
    assert key != result_key(SPEC, BENCH, {**versions(), "torch": "0.0"})
    assert len(key) == 64 and key == digest({"spec": SPEC, "benchmark": BENCH, "versions": versions()})


def test_broken_entries_are_recomputed_not_trusted(tmp_path: Path) -> None:
    warnings: list[str] = []
    store = ResultStore(tmp_path, warn=warnings.append)
    key = result_key(SPEC, BENCH)
    path = store.put(key, SPEC, ["x"], PAYLOAD)
    good = path.read_text()

    path.write_text(good[: len(good) // 2])  # truncated (a crash mid-write by another tool)
    assert store.get(key) is None and "unreadable" in warnings[-1]

    doc = json.loads(good)
    doc["payload"]["summary"]["score"] = 99.0  # edited numbers
    path.write_text(json.dumps(doc))
    assert store.get(key) is None and "checksum" in warnings[-1]

    other = result_key({**SPEC, "mode": "nonreactive"}, BENCH)
    store.path(other).parent.mkdir(parents=True, exist_ok=True)
    store.path(other).write_text(good)  # a file under the wrong name
    assert store.get(other) is None and "key" in warnings[-1]

    path.write_text(json.dumps({"format": "something else"}))
    assert store.get(key) is None and "format" in warnings[-1]
    assert len(warnings) == 4

    store.put(key, SPEC, ["x"], PAYLOAD)  # recomputed: trusted again
    assert store.get(key) is not None
