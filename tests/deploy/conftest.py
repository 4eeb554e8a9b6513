"""Fixtures of the deployment tests: an isolated middleware config, a scenario archive, processes."""

from __future__ import annotations

import secrets
import subprocess
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest

from diffplan.deploy.config import DeployConfig
from diffplan.scenario.datatypes import Scenario
from diffplan.scenario.io import save_scenario
from tests.scenes import road_scenario


def free_road() -> Scenario:
    """The ego at 10 m/s with a lead car 60 m ahead at the same speed (171 steps: 2 s + 15 s)."""
    scn = road_scenario([(0, 0, 0, 10.0), (60, 0, 0, 10.0)])
    return replace(scn, id="road", metadata=replace(scn.metadata, scenario_type="nominal"))


@pytest.fixture
def deploy_cfg() -> DeployConfig:
    """A private namespace on a domain of its own, so that tests never hear other runs."""
    return DeployConfig(domain_id=100 + secrets.randbelow(120), namespace=f"t_{secrets.token_hex(4)}",
                        world_timeout_s=2.0, startup_timeout_s=40.0)


@pytest.fixture(scope="session")
def road_archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_scenario(free_road(), tmp_path_factory.mktemp("deploy") / "road.npz")


@pytest.fixture
def processes() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Processes a test starts; any still running at the end is killed (and the test sees it)."""
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()
