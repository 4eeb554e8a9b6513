"""netgenerate networks, SUMO generation at scale (seeds, workers, resume) and the train/test benchmarks.

Network facts come from sumolib reading the generated file (junction degrees, lane counts, speeds,
signal programs), not from the generator's own record.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from diffplan.cli import main
from diffplan.commands.demo import DEFAULT_SUMO
from diffplan.errors import DataError, DiffplanError
from diffplan.scenario import sumo_corpus, sumo_gen
from diffplan.scenario.datatypes import LightState, Scenario
from diffplan.scenario.loaders import get_loader
from diffplan.scenario.sumo_corpus import TEST, TRAIN, Job, make_jobs, parse_networks, parse_seeds, run_jobs
from diffplan.scenario.sumo_net import convert_network
from diffplan.scenario.sumo_networks import FAMILIES, generated_network, is_generated

sumolib = pytest.importorskip("sumolib")
pytest.importorskip("libsumo")

MINUTES, WARMUP = 0.2, 20.0


@pytest.fixture(scope="module")
def family_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One short recording on layout 1 (2 lanes) of each family."""
    root = tmp_path_factory.mktemp("families")
    return {f: sumo_gen.generate(f"{f}-1", root, minutes=MINUTES, seed=4, warmup_s=WARMUP) for f in FAMILIES}


def _load(folder: Path) -> Scenario:
    return get_loader("sumo").load_recording(folder)


def _same_tracks(a: Scenario, b: Scenario) -> bool:
    fields = ("x", "y", "heading", "vx", "vy", "length", "width", "valid")
    return (a.tracks.ids.tolist() == b.tracks.ids.tolist()
            and all(np.array_equal(getattr(a.tracks, f), getattr(b.tracks, f)) for f in fields)
            and np.array_equal(a.traffic_lights.states, b.traffic_lights.states))


# ---------------------------------------------------------------- generated networks


def test_layout_names_are_canonical_and_cycle_lanes_and_speeds() -> None:
    assert sumo_gen.canonical_network("grid") == "grid-0"
    assert sumo_gen.canonical_network("random-007") == "random-7"
    assert sumo_gen.canonical_network("cross") == "cross"
    assert generated_network("spider-5") == generated_network("spider-5")
    for k in range(4):
        opts = generated_network(f"grid-{k}").options
        i = opts.index("-L")
        assert (opts[i + 1], opts[i + 3]) == (("1", "2")[k % 2], ("13.89", "16.67")[(k // 2) % 2])
    with pytest.raises(DataError, match="network"):
        sumo_gen.network_file("grid-0")  # a generated network has no shipped file


@pytest.mark.parametrize("family", FAMILIES)
def test_generated_networks_load_with_signalised_junctions(family: str, family_logs: dict[str, Path]) -> None:
    folder = family_logs[family]
    assert folder.name == f"{family}-1_s4"
    assert sorted(p.name for p in folder.iterdir()) == ["generation.json", "network.net.xml.gz", "sumo_log.npz"]
    info = json.loads((folder / "generation.json").read_text())
    assert info["network"] == f"{family}-1" and info["net_file"] == "network.net.xml.gz"
    assert info["netgenerate"]["command"][0] == "netgenerate" and "--tls.guess" in info["netgenerate"]["command"]
    assert info["netgenerate"]["version"].startswith("Eclipse SUMO netgenerate")
    net = sumolib.net.readNet(str(folder / "network.net.xml.gz"), withInternal=True, withPrograms=True)
    # every junction of three or more roads is signalised, dead ends are not; 2 lanes on layout 1
    for node in net.getNodes():
        ends = {e.getFromNode().getID() for e in node.getIncoming()}
        ends |= {e.getToNode().getID() for e in node.getOutgoing()}
        neighbours = ends - {node.getID()}  # internal edges lead from the junction to itself
        assert (node.getType() == "traffic_light") == (len(neighbours) >= 3), node.getID()
    assert len(net.getTrafficLights()) == info["traffic_lights"] >= 4
    roads = [e for e in net.getEdges(withInternal=False) if e.allows("passenger")]
    assert {sum(ln.allows("passenger") for ln in e.getLanes()) for e in roads} == {2}
    assert {round(e.getSpeed(), 2) for e in roads} == {13.89}
    log = _load(folder)
    assert set(log.map.lanes) == set(convert_network(folder / "network.net.xml.gz").lanes)
    assert log.metadata.location == f"{family}-1" and log.tracks.num_agents > 5
    tl = log.traffic_lights
    assert len(tl.lane_ids) > 10 and all(log.map.lanes[lid].is_intersection for lid in tl.lane_ids)
    assert {LightState.GREEN, LightState.RED} <= set(np.unique(tl.states).tolist())


def test_grids_carry_pedestrians(family_logs: dict[str, Path]) -> None:
    info = json.loads((family_logs["grid"] / "generation.json").read_text())
    assert info["pedestrians"] > 0 and _load(family_logs["grid"]).map.crosswalks
    fast = generated_network("grid-2")  # 60 km/h: netgenerate guesses no sidewalks, so no one walks
    assert fast.pedestrians_per_hour == 0 and "no sidewalks" in fast.description


def test_generated_light_states_follow_netgenerate_programs(family_logs: dict[str, Path]) -> None:
    """Each static program's phase at time t is known from the program alone (the grid has no actuation)."""
    folder = family_logs["grid"]
    net = sumolib.net.readNet(str(folder / "network.net.xml.gz"), withInternal=True, withPrograms=True)
    log = _load(folder)
    row = {lid: i for i, lid in enumerate(log.traffic_lights.lane_ids)}
    t = WARMUP + log.timestamps
    checked = 0
    for tls in net.getTrafficLights():
        program = next(iter(tls.getPrograms().values()))
        phases = program.getPhases()
        ends = np.cumsum([ph.duration for ph in phases])
        offset = float(program.getOffset())
        tau = (t - offset) % ends[-1]
        phase = np.searchsorted(ends, tau, side="right")
        near = np.min(np.abs(tau[:, None] - np.concatenate([[0.0], ends])[None]), axis=1) < 0.15
        for in_lane, _, link in tls.getConnections():
            via = next((c.getViaLaneID() for c in in_lane.getOutgoing() if c.getTLLinkIndex() == link
                        and c.getTLSID() == tls.getID()), None)
            if via in row:
                expect = np.array([sumo_gen.light_state(phases[p].state[link]) for p in phase])
                assert (log.traffic_lights.states[row[via]] == expect)[~near].all(), via
                checked += 1
    assert checked > 20


# ---------------------------------------------------------------- generation at scale


def test_same_seed_same_log_in_a_worker_process_and_in_process(tmp_path: Path) -> None:
    jobs = [Job("random-5", 1, MINUTES, WARMUP), Job("random-5", 2, MINUTES, WARMUP)]
    outcomes = run_jobs(jobs, tmp_path / "pool", workers=2)
    assert [o.error for o in outcomes] == [None, None] and not any(o.skipped for o in outcomes)
    here = sumo_gen.generate("random-5", tmp_path / "here", minutes=MINUTES, seed=1, warmup_s=WARMUP)
    a, b, other = _load(outcomes[0].path), _load(here), _load(outcomes[1].path)
    assert _same_tracks(a, b)
    assert not _same_tracks(a, other)
    assert set(a.map.lanes) == set(other.map.lanes)  # one layout name, one network


def test_complete_recordings_are_kept_and_changed_ones_redone(tmp_path: Path) -> None:
    job = Job("cross", 2, 0.1, 10.0)
    first = run_jobs([job], tmp_path)[0]
    assert not first.skipped and first.info["seed"] == 2
    stamp = (first.path / "sumo_log.npz").stat().st_mtime_ns
    again = run_jobs([job], tmp_path)[0]
    assert again.skipped and (first.path / "sumo_log.npz").stat().st_mtime_ns == stamp
    assert not sumo_corpus.is_complete(first.path, Job("cross", 2, 0.2, 10.0))  # other minutes
    (first.path / "generation.json").write_text("{ truncated")
    assert not sumo_corpus.is_complete(first.path, job)
    assert not run_jobs([job], tmp_path)[0].skipped


def test_a_failed_recording_is_reported_and_the_others_kept(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = sumo_gen.generate

    def flaky(network: str, out_dir: Path, **kw: Any) -> Path:
        if kw["seed"] == 1:
            raise RuntimeError("simulated SUMO failure")
        return real(network, out_dir, **kw)

    monkeypatch.setattr(sumo_gen, "generate", flaky)
    outcomes = run_jobs(make_jobs(["cross"], [0, 1], 0.1, 5.0), tmp_path)
    assert outcomes[0].error is None and "simulated" in (outcomes[1].error or "")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cross_s0"]
    with pytest.raises(DiffplanError, match=r"1 of 2 recordings failed; first cross_s1"):
        sumo_corpus.raise_failures(outcomes)


def test_cli_generates_many_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["data", "generate-sumo", "-o", str(tmp_path), "--network", "cross", "spider-3", "--seeds", "0-1",
            "--minutes", "0.05", "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "4 recordings" in out and "(4 generated, 0 already complete)" in out and "spider-3" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cross_s0", "cross_s1", "spider-3_s0", "spider-3_s1"]
    assert main(args) == 0
    assert "(0 generated, 4 already complete)" in capsys.readouterr().out


# ---------------------------------------------------------------- benchmarks


def test_benchmarks_are_disjoint_from_each_other_and_from_the_demo() -> None:
    test, train = TEST.jobs(), TRAIN.jobs()
    assert {j.name for j in test}.isdisjoint({j.name for j in train})
    assert all(sumo_corpus.split_of(j.network, j.seed) == "test" for j in test)
    assert all(sumo_corpus.split_of(j.network, j.seed) == "train" for j in train)
    assert all(sumo_corpus.split_of(n, s) == "train" for n, s in DEFAULT_SUMO)
    assert {f"{n}_s{s}" for n, s in DEFAULT_SUMO}.isdisjoint({j.name for j in test})
    # the held-out maps are layouts no training recording uses, one or more of each family
    held_out = {j.network for j in test if is_generated(j.network)}
    assert held_out.isdisjoint({j.network for j in train})
    assert {n.split("-")[0] for n in held_out} == set(FAMILIES)
    assert len({j.network for j in test}) >= 5 and set(sumo_gen.NETWORKS) <= {j.network for j in test}
    assert sumo_corpus.split_of("grid", 1000) == "test" and sumo_corpus.split_of("random-1000", 0) == "test"


def test_cli_benchmark_generates_exactly_its_set(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    asked: list[Job] = []

    def record(jobs: list[Job], out_dir: Path, workers: int = 1, on_done: Any = None) -> list[sumo_corpus.Outcome]:
        asked.extend(jobs)
        return [sumo_corpus.Outcome(j, out_dir / j.name, {}, True, 0.0) for j in jobs]

    monkeypatch.setattr(sumo_corpus, "run_jobs", record)
    assert main(["data", "generate-sumo", "--benchmark", "test", "-o", str(tmp_path), "--no-progress"]) == 0
    assert asked == TEST.jobs() and len(asked) == len(TEST.networks) * len(TEST.seeds)
    written = json.loads((tmp_path / "benchmark.json").read_text())
    assert written["recordings"] == [j.name for j in TEST.jobs()] and "1000" in written["rule"]
    capsys.readouterr()


# ---------------------------------------------------------------- bad arguments


def test_seed_and_network_parsing() -> None:
    assert parse_seeds(["0-3", "2", "7,9"]) == (0, 1, 2, 3, 7, 9)
    assert parse_networks(["cross", "grid", "grid-0", "random-7"]) == ("cross", "grid-0", "random-7")
    assert parse_networks(["all"]) == (*sumo_gen.NETWORKS, "grid-0", "spider-0", "random-0")
    for bad, reason in (("5-2", "A <= B"), ("x", "non-negative"), ("-3", "non-negative"),
                        ("0-2147483648", "2\\*\\*31")):
        with pytest.raises(DataError, match=reason):
            parse_seeds([bad])
    with pytest.raises(DataError, match="unknown SUMO network"):
        parse_networks(["atlantis"])
    with pytest.raises(DataError, match="workers"):
        run_jobs([], Path("unused"), workers=0)


@pytest.mark.parametrize("extra, message", [
    (["--network", "atlantis"], "network='atlantis': unknown SUMO network"),
    (["--network", "grid-x"], "network='grid-x': unknown SUMO network"),
    (["--seeds", "9-3"], "--seeds='9-3': a range A-B needs A <= B"),
    (["--seed", "1", "--seeds", "2"], "give --seed or --seeds, not both"),
    (["--workers", "0"], "--workers=0: must be an integer of at least 1"),
    (["--minutes", "0"], "minutes=0.0: must be positive"),
    (["--benchmark", "test", "--seeds", "1"], "--benchmark test fixes networks, seeds and minutes"),
])
def test_bad_arguments_give_one_line_errors(extra: list[str], message: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "generate-sumo", "-o", str(tmp_path / "out"), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("diffplan: error: ") and "\n" not in err and message in err, err
    assert not any((tmp_path / "out").glob("*_s*"))
