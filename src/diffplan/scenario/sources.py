"""Source groups: the kinds of traffic the recordings come from, for training on one kind and
testing on another (the cross-dataset generalisation table).

A source is what a loader writes into ``Metadata.source`` (and the feature cache into each
sample's ``source``). A group names the sources of one kind of traffic:

- ``urban``: signalised and unsignalised intersections seen by drones or roadside sensors (SinD,
  TAF-BW);
- ``motorway``: motorways and their ramps, seen from above (highD, exiD);
- ``ego-logged``: logs of an ego vehicle's own sensors (nuScenes, Waymo, Argoverse 2);
- ``sumo``: SUMO traffic simulated on real city networks (``diffplan data generate-sumo``).

``resolve_sources`` turns a user's list of group and source names into sources, refusing a name
that is neither with the known names in the message.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

from diffplan.errors import DataError

SOURCE_GROUPS: Mapping[str, tuple[str, ...]] = {
    "urban": ("commonroad-sind", "tafbw"),
    "motorway": ("commonroad-highd", "commonroad-exid"),
    "ego-logged": ("nuscenes", "waymo", "av2-sensor", "av2-forecasting"),
    "sumo": ("sumo",),
}


def group_of(source: str) -> str:
    """The group of one source ("other" for a source no group names)."""
    for group, members in SOURCE_GROUPS.items():
        if source in members:
            return group
    return "other"


def parse_names(text: str) -> tuple[str, ...]:
    """``"urban, sumo"`` -> ``("urban", "sumo")``: comma-separated, blanks dropped, order kept."""
    return tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))


def expand(names: Iterable[str]) -> frozenset[str]:
    """The sources ``names`` stand for: a group name gives its members, any other name itself."""
    return frozenset(s for n in names for s in SOURCE_GROUPS.get(n, (n,)))


def resolve_sources(names: Iterable[str], known: Iterable[str], where: str | Path, field: str) -> frozenset[str]:
    """The sources ``names`` stand for (group names expanded), among the ``known`` ones.

    A name that is neither a group nor a known source is a ``DataError`` on ``where``/``field``
    naming it and listing what is known; so is a selection that keeps none of the known sources
    (e.g. ``ego-logged`` on a cache built from SUMO alone)."""
    known_set, names = set(known), list(names)
    for name in names:
        if name not in SOURCE_GROUPS and name not in known_set:
            raise DataError(where, field, name, f"neither a source group ({', '.join(SOURCE_GROUPS)}) nor a "
                                                f"source of the data ({', '.join(sorted(known_set)) or 'none'})")
    kept = expand(names) & known_set
    if not kept:
        raise DataError(where, field, ",".join(names), f"selects none of the data's sources "
                                                       f"({', '.join(sorted(known_set)) or 'none'})")
    return kept
