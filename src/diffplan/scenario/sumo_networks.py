"""Road networks built by SUMO's ``netgenerate``: grids, spider webs and random networks with traffic lights.

A generated network is named ``<family>-<k>``: ``grid-0``, ``spider-3``, ``random-1000``. The
family fixes the kind of network; the layout index ``k`` fixes everything else, so that a name
always stands for the same network:

- lanes per direction and speed limit cycle with ``k``: ``k % 2`` picks 1 or 2 lanes,
  ``(k // 2) % 2`` picks 13.89 or 16.67 m/s (50 or 60 km/h);
- the size (junctions, block lengths, arms and circles) is drawn from the family's ranges by
  ``numpy.random.default_rng(k)``;
- netgenerate itself gets ``--seed k`` (it shapes the random networks).

The options are a pure function of the name; the network they build is fixed for a SUMO version,
and each recording keeps the netgenerate command, its version and the built file.

Every junction of three or more roads is signalised (``--tls.guess`` with a threshold that catches
them all; dead ends and bends stay unsignalised), with netgenerate's static programs; 50 km/h
grids also get sidewalks and signalised crossings, so they carry pedestrians (netgenerate guesses
no sidewalks along faster roads). A bare family name means layout 0 (``grid`` is ``grid-0``).
"""

from __future__ import annotations

import os
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffplan.errors import DataError

FAMILIES = ("grid", "spider", "random")
_LANES = (1, 2)
_SPEEDS_MPS = (13.89, 16.67)
_MAX_LAYOUT = 2**31
_NAME = re.compile(r"^(?P<family>[a-z]+)(?:-(?P<k>\d+))?$")
#: every family: signals guessed where the incoming lane speeds sum to 40 m/s or more (every
#: junction of three or more roads at these speeds; not dead ends nor two-road bends, which
#: netgenerate's default threshold of 69.4 m/s would also leave out at 1-lane, 50 km/h junctions),
#: static programs, and turnarounds only at dead ends
_COMMON = ("--tls.guess", "--tls.guess.threshold", "40", "--tls.default-type", "static",
           "--no-turnarounds.except-deadend")


def sumo_home() -> Path:
    import sumo

    return Path(sumo.SUMO_HOME)


@dataclass(frozen=True)
class GeneratedNetwork:
    """One netgenerate layout: its canonical name, the netgenerate options and its traffic demand."""

    name: str
    family: str
    layout: int
    options: tuple[str, ...]  #: netgenerate options, all but the output file
    description: str
    vehicles_per_hour: float
    pedestrians_per_hour: float


def is_generated(name: str) -> bool:
    """Whether ``name`` is spelt like a generated network (``<family>[-<k>]`` with a known family)."""
    m = _NAME.match(name)
    return m is not None and m["family"] in FAMILIES


def generated_network(name: str) -> GeneratedNetwork:
    """The layout a generated network's name stands for (DataError for anything else)."""
    m = _NAME.match(name)
    if m is None or m["family"] not in FAMILIES:
        raise DataError("<sumo>", "network", name,
                        f"not a generated network; use <family>-<k> with family in {', '.join(FAMILIES)}")
    k = int(m["k"] or 0)
    if k >= _MAX_LAYOUT:
        raise DataError("<sumo>", "network", name, "layout index must be below 2**31")
    lanes, speed = _LANES[k % 2], _SPEEDS_MPS[(k // 2) % 2]
    rng = np.random.default_rng(k)
    common = ("-L", str(lanes), "-S", f"{speed}", "--seed", str(k), *_COMMON)
    road = f"{lanes} lane{'s' if lanes > 1 else ''} per direction, {speed * 3.6:.0f} km/h"
    family = m["family"]
    if family == "grid":
        nx, ny, block = int(rng.integers(3, 5)), int(rng.integers(3, 5)), int(rng.choice((100, 125, 150, 175)))
        opts: tuple[str, ...] = (
            "--grid", "--grid.x-number", str(nx), "--grid.y-number", str(ny), "--grid.length", str(block),
            "--grid.attach-length", "100", "--sidewalks.guess", "--crossings.guess")
        # netgenerate guesses sidewalks only on roads of at most 13.89 m/s (--sidewalks.guess.max-speed)
        walkable = speed <= 13.89
        desc = (f"generated: {nx}x{ny} signalised grid, {block} m blocks, "
                f"{'sidewalks and crossings' if walkable else 'no sidewalks'}, {road}")
        demand, peds = 300.0 * (nx + ny) * lanes, 400.0 if walkable else 0.0
    elif family == "spider":
        arms, circles, radius = int(rng.integers(4, 7)), int(rng.integers(2, 4)), int(rng.choice((100, 125, 150)))
        opts = ("--spider", "--spider.arm-number", str(arms), "--spider.circle-number", str(circles),
                "--spider.space-radius", str(radius), "--spider.omit-center", "--spider.attach-length", "100")
        desc = f"generated: spider web of {arms} arms x {circles} rings, {radius} m apart, signalised, {road}"
        demand, peds = 300.0 * arms * lanes, 0.0
    else:
        iterations = int(rng.integers(30, 61))
        opts = ("--rand", "--rand.iterations", str(iterations), "--rand.bidi-probability", "1",
                "--rand.min-distance", "100", "--rand.max-distance", "200", "--rand.min-angle", "45")
        desc = f"generated: random network ({iterations} growth steps, seed {k}), signalised, {road}"
        demand, peds = 40.0 * iterations * lanes, 0.0
    return GeneratedNetwork(f"{family}-{k}", family, k, (*opts, *common), desc, demand, peds)


def netgenerate_binary() -> Path:
    """The netgenerate executable of the installed SUMO (the eclipse-sumo wheel ships it)."""
    path = sumo_home() / "bin" / "netgenerate"
    if not path.is_file():
        raise DataError(path, "netgenerate", str(path), "SUMO's netgenerate is not installed")
    return path


def netgenerate_version() -> str:
    out = subprocess.run([str(netgenerate_binary()), "--version"], capture_output=True, text=True, check=False)
    return out.stdout.splitlines()[0].strip() if out.stdout else "unknown"


def netgenerate_command(net: GeneratedNetwork, file_name: str) -> list[str]:
    """The netgenerate command line writing ``net`` to ``file_name`` in the working folder (relative,
    so that the record does not depend on where it ran)."""
    return ["netgenerate", *net.options, "--no-warnings", "true", "-o", file_name]


def build_network(net: GeneratedNetwork, path: Path) -> list[str]:
    """Write the network to ``path`` (``.net.xml`` or ``.net.xml.gz``); returns the command it ran."""
    path = Path(path)
    cmd = netgenerate_command(net, path.name)
    env = {**os.environ, "SUMO_HOME": str(sumo_home())}
    done = subprocess.run([str(netgenerate_binary()), *cmd[1:]], cwd=path.parent, env=env,
                          capture_output=True, text=True, check=False)
    if done.returncode != 0 or not path.is_file():
        reason = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise DataError(path, "netgenerate", net.name, f"netgenerate failed ({reason[0]})")
    return cmd
