"""The feature cache: manifest, split by recording, reuse, corruption and staleness, atomic writes."""

from __future__ import annotations

import itertools
import json
import os
import shutil
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

import diffplan.features.dataset as ds
from diffplan.errors import DataError
from diffplan.features.batch import FeatureConfig, PlanningBatch, PlanningFeatures
from diffplan.features.builder import features_from_scenario
from diffplan.features.dataset import CachedDataset, ChunkShuffleSampler, build_dataset, make_loader, split_recordings
from diffplan.scenario.augmentation import SampleSpec, recenter
from diffplan.scenario.loaders import get_loader
from tests.features.hand_scenes import log_of, straight, tracks, write_sumo_recording

NAMES = ["rec_a", "rec_b", "rec_c", "rec_d", "rec_e"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("logs")
    for k, name in enumerate(NAMES):
        rows = [straight(0, 0, 8.0 + k), straight(20, 3.5, 9.0), straight(-10, 3.5, 14.0)]
        write_sumo_recording(log_of(tracks(rows)), root, name)
    return root


@pytest.fixture(scope="module")
def cache(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cache") / "ds"
    build_dataset([data_dir], out, augment="interaction", radius=50.0, chunk_size=3)
    return out


def fresh_copy(cache: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(cache, dst)
    return dst


# ------------------------------------------------------------------ split

def test_split_rule() -> None:
    recs = [("a", f"r{i}") for i in (8, 3, 0, 5, 1, 7, 2, 6, 4)] + [("b", "x"), ("b", "y"), ("c", "only")]
    recs += [("d", n) for n in ("p", "q", "r")]
    splits, notes = split_recordings(recs)
    assert {r for (s, r), v in splits.items() if s == "a" and v == "val"} == {"r3", "r7"}  # sorted index 3, 7
    assert splits[("b", "y")] == "val" and splits[("b", "x")] == "train"
    assert splits[("d", "r")] == "val" and splits[("d", "p")] == splits[("d", "q")] == "train"
    assert splits[("c", "only")] == "train" and len(notes) == 1 and "single recording" in notes[0]


def test_manifest_counts_and_no_recording_on_both_sides(cache: Path) -> None:
    manifest = json.loads((cache / "manifest.json").read_text())
    index = json.loads((cache / "samples.json").read_text())
    assert manifest["schema_version"] == ds.SCHEMA_VERSION and manifest["num_samples"] == len(index) > 0
    assert manifest["per_source"] == {"sumo": len(index)}
    assert manifest["per_split"]["val"] == sum(s["split"] == "val" for s in index) > 0
    assert manifest["split"]["recordings"]["val"] == ["sumo:rec_d"]  # sorted index 3 of 5
    assert manifest["options"]["augment"] == "interaction" and manifest["options"]["radius_m"] == 50.0
    assert manifest["original"] == 8 * len(NAMES)  # one designated ego per sample time (8 per 17.1 s log)
    assert manifest["augmented"] == sum(s["augmented"] for s in index)
    assert manifest["per_behaviour"]["high_speed"] == sum("high_speed" in s["behaviours"] for s in index)
    sides: dict[str, set[str]] = {}
    for s in index:
        sides.setdefault(s["recording"], set()).add(s["split"])
    assert all(len(v) == 1 for v in sides.values()) and set(sides) == set(NAMES)
    for c in manifest["chunks"]:  # every chunk holds one recording, on that recording's side
        members = [s for s in index if manifest["chunks"][s["chunk"]] is c]
        assert {s["recording"] for s in members} == {c["recording"]} and {s["split"] for s in members} == {c["split"]}
        assert len(members) == c["num_samples"] <= 3
    assert len({s["id"] for s in index}) == len(index)


def test_every_vehicle_subjects_in_two_workers_equal_one_worker(data_dir: Path, tmp_path: Path) -> None:
    one = build_dataset([data_dir], tmp_path / "one", augment="interaction", subjects="all", chunk_size=4)
    two = build_dataset([data_dir], tmp_path / "two", augment="interaction", subjects="all", chunk_size=4, workers=2)
    index = json.loads((tmp_path / "one" / "samples.json").read_text())
    assert json.loads((tmp_path / "two" / "samples.json").read_text()) == index
    assert [c["file"] for c in one.chunks] == [c["file"] for c in two.chunks]
    a, b = CachedDataset(tmp_path / "one", "train"), CachedDataset(tmp_path / "two", "train")
    for i in (0, len(a) // 2, len(a) - 1):
        for f in fields(PlanningFeatures):
            np.testing.assert_array_equal(getattr(a[i], f.name), getattr(b[i], f.name), err_msg=f.name)
    # three vehicles, each usable at every one of the 8 sample times of every log
    assert one.num_samples == 3 * 8 * len(NAMES) and len({(s["recording"], s["subject_id"], s["step"])
                                                         for s in index}) == one.num_samples
    rules = one.data["per_source_rule_split"]["sumo"]
    assert sum(sum(v.values()) for v in rules.values()) == one.num_samples
    assert sum(rules["original"].values()) == 8 * len(NAMES)
    assert sum(rules["every-vehicle"].values()) == sum(s["rule"] == "all" for s in index) > 0
    assert rules["original"]["val"] == 8  # rec_d
    assert one.options["augmentation"]["subjects"] == "all"
    with pytest.raises(DataError, match="workers"):
        build_dataset([data_dir], tmp_path / "bad", workers=0)


def test_kill_9_leftovers_are_cleared_by_the_next_build(data_dir: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)  # a process that has exited
    out = tmp_path / "ds"
    stale = tmp_path / f".ds.tmp-{pid}-deadbeef"
    (stale / "chunks").mkdir(parents=True)
    live = tmp_path / f".ds.tmp-{os.getpid()}-cafe0000"  # this process: a build still running
    live.mkdir()
    old = tmp_path / ".ds.old-12345678"
    old.mkdir()
    build_dataset([data_dir], out, chunk_size=4)
    assert not stale.exists() and not old.exists() and live.exists()
    assert CachedDataset(out, "train").samples


def test_skip_bad_leaves_out_a_broken_recording_and_says_so(data_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "logs"
    shutil.copytree(data_dir, root)
    bad = root / "rec_b" / "sumo_log.npz"
    bad.write_bytes(bad.read_bytes()[:200])  # truncated
    with pytest.raises(DataError, match=r"sumo_log\.npz"):
        build_dataset([root], tmp_path / "strict")
    assert not (tmp_path / "strict").exists()
    m = build_dataset([root], tmp_path / "ds", skip_bad=True, workers=2)
    assert [Path(s["path"]).parent.name for s in m.data["skipped"]] == ["rec_b"]
    assert "sumo_log.npz" in m.data["skipped"][0]["error"]
    assert "rec_b" not in {c["recording"] for c in m.chunks} and m.num_samples == 8 * (len(NAMES) - 1)
    lines: list[str] = []
    build_dataset([root], tmp_path / "ds", skip_bad=True, log=lines.append)
    assert lines and lines[0].startswith("rebuilding")  # never reused as complete


# ------------------------------------------------------------------ reading

def test_cached_samples_equal_freshly_built_features(cache: Path, data_dir: Path) -> None:
    train = CachedDataset(cache, "train")
    val = CachedDataset(cache, "val")
    assert len(train) + len(val) == json.loads((cache / "manifest.json").read_text())["num_samples"]
    for dset in (train, val):
        for i in (0, len(dset) - 1):
            meta = dset.samples[i]
            log = get_loader("sumo").load_recording(data_dir / meta["recording"])
            scn = recenter(log, SampleSpec(meta["subject_id"], meta["step"], meta["augmented"]))
            want = features_from_scenario(scn, meta["subject_id"], meta["step"], scn.route)
            got = dset[i]
            for f in fields(PlanningFeatures):
                np.testing.assert_array_equal(getattr(got, f.name), getattr(want, f.name), err_msg=f.name)


def test_loader_and_chunk_sampler(cache: Path) -> None:
    train = CachedDataset(cache, "train", cfg=FeatureConfig(), cache_chunks=2)
    order = list(ChunkShuffleSampler(train, seed=1))
    assert sorted(order) == list(range(len(train)))
    chunks = [train.chunk_of(i) for i in order]
    # windows of 2 chunks (the LRU size): each chunk is read inside one window, never revisited later
    last_seen = {c: max(k for k, c2 in enumerate(chunks) if c2 == c) for c in set(chunks)}
    first_seen = {c: chunks.index(c) for c in set(chunks)}
    spans = sorted((first_seen[c], last_seen[c]) for c in set(chunks))
    for k in range(0, len(spans), 2):  # chunks of one window overlap each other, not the next window
        window = spans[k:k + 2]
        assert all(b[0] > a[1] for a in window for b in spans[k + 2:])
    unwindowed = list(ChunkShuffleSampler(train, seed=1, window=1))
    single = [train.chunk_of(i) for i in unwindowed]
    assert sum(a != b for a, b in itertools.pairwise(single)) == len(set(single)) - 1  # window 1: chunk by chunk
    assert list(ChunkShuffleSampler(train, seed=1)) == order
    batches = list(make_loader(train, batch_size=4, shuffle=True))
    assert all(isinstance(b, PlanningBatch) for b in batches)
    assert sum(b.batch_size for b in batches) == len(train)
    assert tuple(batches[0].agent_history.shape[1:]) == (20, 21, 7)


# ------------------------------------------------------------------ reuse, corruption, staleness

def test_reuse_when_nothing_changed(cache: Path, data_dir: Path) -> None:
    chunk = cache / json.loads((cache / "manifest.json").read_text())["chunks"][0]["file"]
    before = chunk.stat().st_mtime_ns
    lines: list[str] = []
    m = build_dataset([data_dir], cache, augment="interaction", radius=50.0, chunk_size=3, log=lines.append)
    assert lines and lines[0].startswith("reusing") and chunk.stat().st_mtime_ns == before
    assert m.num_samples == json.loads((cache / "manifest.json").read_text())["num_samples"]


def test_input_content_not_its_modification_time_decides_reuse(data_dir: Path, tmp_path: Path) -> None:
    import os

    src = tmp_path / "logs"
    shutil.copytree(data_dir, src)
    out = tmp_path / "ds"
    build_dataset([src], out, augment="none", chunk_size=3)
    files = sorted(p for p in src.rglob("*") if p.is_file())
    for p in files:  # the same data provisioned anew: other modification times
        os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 10**12))
    lines: list[str] = []
    build_dataset([src], out, augment="none", chunk_size=3, log=lines.append)
    assert lines and lines[0].startswith("reusing")
    # one byte of content changed (same size): stale
    victim = files[0]
    raw = bytearray(victim.read_bytes())
    raw[-2] = ord("7") if raw[-2] != ord("7") else ord("8")
    victim.write_bytes(bytes(raw))
    lines.clear()
    build_dataset([src], out, augment="none", chunk_size=3, log=lines.append)
    assert not lines or not lines[0].startswith("reusing")


def test_corrupted_chunk_is_refused_then_rebuilt(cache: Path, data_dir: Path, tmp_path: Path) -> None:
    out = fresh_copy(cache, tmp_path)
    chunk = out / json.loads((out / "manifest.json").read_text())["chunks"][0]["file"]
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    with pytest.raises(DataError, match="rebuild"):
        CachedDataset(out, "train")
    lines: list[str] = []
    build_dataset([data_dir], out, augment="interaction", radius=50.0, chunk_size=3, log=lines.append)
    assert lines and "rebuilding" in lines[0] and "checksum" in lines[0]
    assert len(CachedDataset(out, "train")) == len(CachedDataset(cache, "train"))


def test_missing_or_edited_index_is_refused(cache: Path, tmp_path: Path) -> None:
    out = fresh_copy(cache, tmp_path)
    index = json.loads((out / "samples.json").read_text())
    index[0]["row"] = 2
    (out / "samples.json").write_text(json.dumps(index))
    with pytest.raises(DataError, match="index"):
        CachedDataset(out, "val")
    (out / "samples.json").unlink()
    with pytest.raises(DataError, match="index"):
        CachedDataset(out, "val")


def test_stale_schema_config_or_options(cache: Path, data_dir: Path, tmp_path: Path) -> None:
    out = fresh_copy(cache, tmp_path)
    with pytest.raises(DataError, match="feature config"):
        CachedDataset(out, "train", cfg=FeatureConfig(num_agents=8))
    lines: list[str] = []
    m = build_dataset([data_dir], out, augment="interaction", radius=20.0, chunk_size=3, log=lines.append)
    assert "other options" in lines[0] and "radius_m" in lines[0] and m.options["radius_m"] == 20.0
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["schema_version"] = ds.SCHEMA_VERSION + 1
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="schema"):
        CachedDataset(out, "train")
    assert ds.cache_problem(out, m.options) is not None
    (out / "manifest.json").write_text("{not json")
    with pytest.raises(DataError, match="unreadable"):
        CachedDataset(out, "train")


def test_a_crash_leaves_no_half_cache(data_dir: Path, cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                      ) -> None:
    calls = {"n": 0}
    real = ds.features_from_scenario

    def flaky(*args: object, **kw: object) -> PlanningFeatures:
        calls["n"] += 1
        if calls["n"] > 10:
            raise RuntimeError("simulated crash")
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(ds, "features_from_scenario", flaky)
    new = tmp_path / "new"
    with pytest.raises(RuntimeError):
        build_dataset([data_dir], new, augment="none")
    assert not new.exists()
    old = fresh_copy(cache, tmp_path)
    before = (old / "manifest.json").read_text()
    calls["n"] = 0
    with pytest.raises(RuntimeError):
        build_dataset([data_dir], old, augment="random", radius=50.0, chunk_size=3)
    assert (old / "manifest.json").read_text() == before and len(CachedDataset(old, "train")) > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp or old folders left


def test_bad_inputs(data_dir: Path, cache: Path, tmp_path: Path) -> None:
    precious = tmp_path / "mine"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    with pytest.raises(DataError, match="not a dataset cache"):
        build_dataset([data_dir], precious)
    assert (precious / "notes.txt").exists()
    with pytest.raises(DataError, match="no recording"):
        build_dataset([precious], tmp_path / "x", fmt="sumo")
    with pytest.raises(DataError, match="augment"):
        build_dataset([data_dir], tmp_path / "y", augment="everything")
    with pytest.raises(DataError, match="radius"):
        build_dataset([data_dir], tmp_path / "y", radius=0.0)
    with pytest.raises(DataError, match="split"):
        CachedDataset(cache, "test")
    with pytest.raises(DataError, match="no dataset cache"):
        CachedDataset(tmp_path / "nowhere", "train")


def test_cli_build_prints_the_report(data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from diffplan.cli import main

    out = tmp_path / "cli"
    rc = main(["dataset", "build", "--data", str(data_dir), "--augment", "random", "--radius", "40", "--seed", "2",
               "--sample-every", "20", "-o", str(out)])
    text = capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert rc == 0 and manifest["options"]["augment"] == "random" and manifest["options"]["sample_every"] == 20
    assert manifest["original"] == 4 * len(NAMES)  # sample steps 20, 40, 60, 80
    assert "samples in" in text and "val recordings: sumo:rec_d" in text and "low_ttc" in text
    assert main(["dataset", "build", "--data", str(tmp_path / "missing"), "-o", str(tmp_path / "z")]) == 2
    assert "does not exist" in capsys.readouterr().err
