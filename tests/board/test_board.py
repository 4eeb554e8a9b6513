"""The evaluation board: its data against the run files, hostile run files, and the pages in a real
headless Chromium (Debian's package, driven by its ChromeDriver through Selenium): the table sorts
and filters, the paired view shows ``diffplan compare``'s numbers, a scenario page plays, the
rollout drawn where the record puts the ego, and no page makes a request off the disk."""

from __future__ import annotations

import io
import json
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from diffplan.board.build import build_board
from diffplan.board.load import read_runs
from diffplan.cli import main
from diffplan.errors import DataError
from diffplan.evaluation import rollout
from diffplan.evaluation.compare import compare, read_run
from diffplan.experiments.store import ResultStore

CHROMIUM, DRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
EGO_RGB = (0xC4, 0x4E, 0x52)


@pytest.fixture(scope="module")
def runs(data_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """IDM and PDM-Closed on three real TAF-BW scenarios, as ``diffplan evaluate`` leaves them."""
    root = tmp_path_factory.mktemp("evals")
    out = {}
    for planner in ("idm", "pdm-closed"):
        out[planner] = root / planner
        assert main(["evaluate", "--data", str(data_root / "tafbw"), "--max-scenarios", "3", "--planner", planner,
                     "--animate", "0", "-o", str(out[planner])]) == 0
    return out


@pytest.fixture(scope="module")
def board(runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("board")
    summary = build_board([runs["idm"], runs["pdm-closed"]], out)
    assert (summary.runs, summary.scenarios, summary.rollouts) == (2, 3, 6)
    return out


def _summary(path: Path) -> dict[str, Any]:
    return json.loads((path / "summary.json").read_text())


def _index(board: Path) -> dict[str, Any]:
    text = (board / "data" / "index.js").read_text()
    return json.loads(text.removeprefix("window.BOARD_INDEX = ").removesuffix(";\n"))


def test_the_boards_numbers_are_the_run_files(board: Path, runs: dict[str, Path]) -> None:
    idx = _index(board)
    assert [r["name"] for r in idx["runs"]] == ["idm", "pdm-closed"]
    for k, planner in enumerate(("idm", "pdm-closed")):
        s = _summary(runs[planner])
        run = idx["runs"][k]
        assert run["score"] == pytest.approx(s["score"])  # both × 100
        assert [run["low"], run["high"]] == pytest.approx(s["score_ci95"])
        rows = {r["scenario"]: r for r in idx["rows"] if r["run"] == k}
        for row in s["per_scenario"]:
            got = rows[row["id"]]
            assert got["score"] == row["score"] and got["failure"] == row["failure"]
            assert got["metrics"] == [row["metrics"].get(m) for m in idx["metrics"]]
            assert got["rollout"]
    _, other = compare([read_run(runs["idm"]), read_run(runs["pdm-closed"])])
    pair = idx["pairs"]["0,1"]
    assert other.paired is not None
    assert (pair["mean"], pair["low"], pair["high"]) == pytest.approx(
        (other.paired.difference.mean, other.paired.difference.low, other.paired.difference.high))
    assert (pair["better"], pair["worse"], pair["same"]) == (other.paired.better, other.paired.worse,
                                                             other.paired.same)


def test_bad_run_folders_name_the_file_and_field(tmp_path: Path, runs: dict[str, Path]) -> None:
    with pytest.raises(DataError, match=r"no summary\.json"):
        read_runs([tmp_path])
    bad = tmp_path / "bad"
    shutil.copytree(runs["idm"], bad)
    s = _summary(bad)
    s["per_scenario"][1]["score"] = 7
    (bad / "summary.json").write_text(json.dumps(s))
    with pytest.raises(DataError) as err:
        read_runs([bad])
    assert err.value.field == "per_scenario[1].score" and err.value.value == 7
    (bad / "summary.json").write_text("{" * 100_000)
    with pytest.raises(DataError):
        read_runs([bad])
    rec = bad / "rollouts" / f"{rollout.safe_name(s['per_scenario'][0]['id'])}.json.gz"
    (bad / "summary.json").write_text(json.dumps(_summary(runs["idm"])))
    rec.write_bytes(b"\x1f\x8b broken")  # one damaged record: the board is built, without it
    board = build_board([bad], tmp_path / "board")
    assert board.rollouts == 2 and len(board.warnings) == 1 and "gzip" in board.warnings[0]
    page = (board.out / "data" / "scn" / f"{rollout.safe_name(s['per_scenario'][0]['id'])}.js").read_text()
    data = json.loads(page.removeprefix("window.BOARD_SCENARIO = ").removesuffix(";\n"))
    assert data["rollouts"] == [] and "gzip" in data["unreadable"][0]["error"]


def test_experiment_results_are_runs_per_cell_mode_and_seed(tmp_path: Path, runs: dict[str, Path]) -> None:
    rows = _summary(runs["idm"])["per_scenario"]
    results = [{"scenario_id": r["id"], "scenario_type": r["type"], "source": r["source"], "score": r["score"],
                "metrics": r["metrics"], "failure": r["failure"], "reasons": r["reasons"]} for r in rows]
    store = ResultStore(tmp_path / "exp" / "results")
    for seed in (0, 1):
        spec = {"mode": "reactive", "planner": "learned", "model": {"train": {"seed": seed}}}
        store.put(f"{seed:02d}" + "a" * 62, spec, ["components/M1"], {"results": results, "summary": {}})
    got = read_runs([tmp_path / "exp", runs["idm"]])
    assert [r.name for r in got] == ["components/M1 R s0", "components/M1 R s1", "idm"]
    assert [r.score for r in got[0].rows] == [r["score"] for r in rows] and got[0].rollouts is None
    path = store.path("00" + "a" * 62)
    path.write_text(path.read_text().replace('"score": 1.0', '"score": 0.5', 1))  # no longer its checksum
    with pytest.raises(DataError, match="damaged result-store entry"):
        read_runs([tmp_path / "exp"])


# ----------------------------------------------------------------------------- in the browser
@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not (CHROMIUM.is_file() and DRIVER.is_file()):
        pytest.skip("Debian's chromium and chromium-driver are not installed (`make test` installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,1400",
                "--force-device-scale-factor=1", "--disable-dev-shm-usage"):
        opts.add_argument(arg)
    opts.binary_location = str(CHROMIUM)
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    driver = webdriver.Chrome(service=Service(str(DRIVER)), options=opts)
    try:
        yield driver
    finally:
        driver.quit()


def _open(driver: Any, page: Path) -> None:
    driver.get_log("performance")  # drop what earlier pages logged
    driver.get(page.as_uri())
    for _ in range(50):
        if driver.execute_script("return document.readyState") == "complete":
            break
        time.sleep(0.05)
    errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors


def _requests(driver: Any) -> list[str]:
    urls = []
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg["method"] == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
    return urls + driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")


def _table(driver: Any, table_id: str) -> list[dict[str, str]]:
    return driver.execute_script(f"""
        return [...document.querySelectorAll('#{table_id} tbody tr')].map(tr => ({{
            scenario: tr.dataset.scenario, run: tr.dataset.run,
            cells: [...tr.children].map(td => td.textContent)}}));""")


def _screenshot(driver: Any, path: Path) -> np.ndarray:
    from PIL import Image

    png = driver.get_screenshot_as_png()
    path.write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def test_the_table_sorts_and_filters_as_the_run_files_say(browser: Any, board: Path, runs: dict[str, Path],
                                                         tmp_path: Path) -> None:
    from selenium.webdriver.support.ui import Select

    _open(browser, board / "index.html")
    idx = _index(board)
    rows = _table(browser, "scores")
    assert len(rows) == 6 and browser.find_element("id", "count").text == "6 of 6 rows"
    img = _screenshot(browser, tmp_path / "index.png")
    assert img.std() > 10  # something is drawn
    scores = {(r["scenario"], str(r["run"])): r["score"] for r in idx["rows"]}
    col = 5  # scenario, type, source, run, mode, score
    browser.find_element("css selector", "th[data-key='score']").click()  # numbers sort high first
    shown = _table(browser, "scores")
    assert [float(r["cells"][col]) for r in shown] == sorted((round(100 * v, 1) for v in scores.values()),
                                                            reverse=True)
    assert [float(r["cells"][col]) for r in shown] == [round(100 * scores[(r["scenario"], r["run"])], 1)
                                                       for r in shown]
    browser.find_element("css selector", "th[data-key='score']").click()
    assert [float(r["cells"][col]) for r in _table(browser, "scores")] == sorted(round(100 * v, 1)
                                                                               for v in scores.values())
    Select(browser.find_element("id", "f-run")).select_by_value("1")
    shown = _table(browser, "scores")
    assert {r["run"] for r in shown} == {"1"} and len(shown) == 3
    assert browser.find_element("id", "count").text == "3 of 6 rows"
    Select(browser.find_element("id", "f-run")).select_by_value("")
    m = "ego_progress_along_expert_route"
    Select(browser.find_element("id", "f-metric")).select_by_value(m)
    expect = sorted((row["id"], str(k)) for k, p in enumerate(("idm", "pdm-closed"))
                    for row in _summary(runs[p])["per_scenario"] if row["metrics"][m] is not None
                    and row["metrics"][m] < 1)
    assert sorted((r["scenario"], r["run"]) for r in _table(browser, "scores")) == expect
    Select(browser.find_element("id", "f-metric")).select_by_value("")
    kind = _summary(runs["idm"])["per_scenario"][0]["type"]
    Select(browser.find_element("id", "f-type")).select_by_value(kind)
    n = sum(1 for p in ("idm", "pdm-closed") for row in _summary(runs[p])["per_scenario"] if row["type"] == kind)
    assert len(_table(browser, "scores")) == n
    assert all(u.startswith("file://") for u in _requests(browser))


def test_the_paired_view_shows_compare_and_disagreements_first(browser: Any, board: Path,
                                                               runs: dict[str, Path], tmp_path: Path) -> None:
    from selenium.webdriver.support.ui import Select

    _open(browser, board / "paired.html")
    _screenshot(browser, tmp_path / "paired.png")
    _, other = compare([read_run(runs["idm"]), read_run(runs["pdm-closed"])])
    assert other.paired is not None
    d = other.paired.difference
    verdict = browser.find_element("id", "verdict").text
    assert f"{d.mean:.2f} [{d.low:.2f}, {d.high:.2f}]" in verdict and f"on {d.n} common" in verdict
    a = {r["id"]: r["score"] for r in _summary(runs["idm"])["per_scenario"]}
    b = {r["id"]: r["score"] for r in _summary(runs["pdm-closed"])["per_scenario"]}
    shown = _table(browser, "pairs")
    diffs = [float(r["cells"][4]) for r in shown]
    assert diffs == [round(100 * (b[r["scenario"]] - a[r["scenario"]]), 1) for r in shown]
    assert [abs(x) for x in diffs] == sorted((abs(x) for x in diffs), reverse=True)
    Select(browser.find_element("id", "p-a")).select_by_value("1")
    Select(browser.find_element("id", "p-b")).select_by_value("0")
    flipped = (-d.mean + 0.0, -d.high + 0.0, -d.low + 0.0)  # + 0.0: no "-0.00" for an exact zero
    assert "{:.2f} [{:.2f}, {:.2f}]".format(*flipped) in browser.find_element("id", "verdict").text
    assert all(u.startswith("file://") for u in _requests(browser))


def test_a_scenario_page_plays_the_rollouts_where_the_records_put_them(browser: Any, board: Path,
                                                                      runs: dict[str, Path],
                                                                      tmp_path: Path) -> None:
    row = _summary(runs["pdm-closed"])["per_scenario"][0]
    name = rollout.safe_name(row["id"])
    _open(browser, board / "scenarios" / f"{name}.html")
    assert browser.find_element("id", "scenario-id").text == row["id"]
    results = browser.execute_script("""return [...document.querySelectorAll('#results tr[data-run]')]
        .map(tr => [tr.dataset.run, tr.querySelector('.score').textContent])""")
    score = {"0": _summary(runs["idm"]), "1": _summary(runs["pdm-closed"])}
    for run, text in results:
        want = next(r["score"] for r in score[run]["per_scenario"] if r["id"] == row["id"])
        assert text == f"{100 * want:.1f}"
    reasons = browser.find_element("id", "results").text
    for why in row["reasons"].values():
        assert why in reasons
    k = 60
    browser.execute_script(f"const s = document.getElementById('time'); s.value = '{k}';"
                           "s.dispatchEvent(new Event('input'));")
    assert browser.find_element("id", "clock").text == f"t = {k * 0.1:.1f} s"
    for view in range(2):
        browser.execute_script(f"window.boardViews[{view}].canvas.scrollIntoView();")
        run = browser.execute_script(f"return window.boardViews[{view}].r.run")
        planner = ("idm", "pdm-closed")[run]
        rec = rollout.read(runs[planner] / "rollouts" / f"{name}.json.gz")
        x, y = browser.execute_script(
            f"const v = window.boardViews[{view}], r = v.canvas.getBoundingClientRect();"
            f"const p = v.toCanvas({rec.ego[k, 0]}, {rec.ego[k, 1]});"
            "return [r.left + v.canvas.clientLeft + p[0], r.top + v.canvas.clientTop + p[1]];")
        img = _screenshot(browser, tmp_path / f"scenario-{view}.png")
        pixel = img[round(y), round(x)]
        assert np.abs(pixel.astype(int) - EGO_RGB).max() <= 12, (planner, pixel)  # the ego box is there
        ahead = rec.ego[k, :2] + 25.0 * np.array([np.cos(rec.ego[k, 2]), np.sin(rec.ego[k, 2])])
        x2, y2 = browser.execute_script(
            f"const v = window.boardViews[{view}], r = v.canvas.getBoundingClientRect();"
            f"const p = v.toCanvas({ahead[0]}, {ahead[1]});"
            "return [r.left + v.canvas.clientLeft + p[0], r.top + v.canvas.clientTop + p[1]];")
        assert np.abs(img[round(y2), round(x2)].astype(int) - EGO_RGB).max() > 40  # not 25 m ahead
    browser.find_element("id", "play").click()
    time.sleep(0.6)
    browser.find_element("id", "play").click()
    assert int(browser.find_element("id", "time").get_attribute("value")) > k
    assert all(u.startswith("file://") for u in _requests(browser))


def test_hostile_text_in_a_run_file_stays_text(browser: Any, runs: dict[str, Path], tmp_path: Path) -> None:
    evil = tmp_path / "evil"
    shutil.copytree(runs["idm"], evil)
    s = _summary(evil)
    attack = '</script><img src="https://example.com/x.png" onerror="document.title=\'owned\'">'
    s["per_scenario"][0]["failure"] = attack
    s["per_scenario"][0]["reasons"] = {"no_ego_at_fault_collisions": attack}
    (evil / "summary.json").write_text(json.dumps(s))
    name = rollout.safe_name(s["per_scenario"][0]["id"])
    (evil / "rollouts" / f"{name}.json.gz").write_bytes(b"damaged")
    out = build_board([evil], tmp_path / "board")
    _open(browser, out.out / "index.html")
    assert browser.title != "owned" and not browser.find_elements("css selector", "#scores img")
    assert attack in browser.find_element("id", "scores").text
    _open(browser, out.out / "scenarios" / f"{name}.html")
    assert browser.title != "owned" and not browser.find_elements("css selector", "img")
    assert "its rollout record could not be read" in browser.find_element("css selector", ".unreadable").text
    assert browser.find_elements("id", "no-rollouts")
    assert all(u.startswith("file://") for u in _requests(browser))
