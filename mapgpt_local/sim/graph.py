"""One scan's navigation graph, loaded from a MatterSim ``<scan>_connectivity.json``."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import networkx as nx

from ..errors import DataError


@dataclass
class NavGraph:
    """Included viewpoints, their positions and the edges the agent may travel.

    Shortest-path lengths and paths are computed per source on first use and
    cached, so scoring a whole split touches each goal's Dijkstra tree once.
    """

    scan: str
    graph: nx.Graph
    positions: dict[str, tuple[float, float, float]]
    rotations: dict[str, tuple[tuple[float, ...], ...]] = field(default_factory=dict, repr=False)
    """The rotation part of each viewpoint's pose (its skybox's orientation), row by row."""
    _lengths: dict[str, dict[str, float]] = field(default_factory=dict, repr=False)
    _paths: dict[str, dict[str, list[str]]] = field(default_factory=dict, repr=False)

    def __contains__(self, viewpoint: str) -> bool:
        return viewpoint in self.positions

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def viewpoints(self) -> list[str]:
        return list(self.positions)

    def neighbours(self, viewpoint: str) -> list[str]:
        self.require(viewpoint)
        return list(self.graph.neighbors(viewpoint))

    def has_edge(self, a: str, b: str) -> bool:
        return self.graph.has_edge(a, b)

    def edge_length(self, a: str, b: str) -> float:
        if not self.graph.has_edge(a, b):
            raise DataError(f"scan {self.scan}: no edge between {a} and {b}")
        return self.graph.edges[a, b]["weight"]

    def require(self, viewpoint: str) -> None:
        if viewpoint not in self.positions:
            raise DataError(f"scan {self.scan}: unknown viewpoint {viewpoint!r}")

    def _tree(self, source: str) -> dict[str, float]:
        if source not in self._lengths:
            self.require(source)
            lengths, paths = nx.single_source_dijkstra(self.graph, source, weight="weight")
            self._lengths[source] = lengths
            self._paths[source] = paths
        return self._lengths[source]

    def distance(self, a: str, b: str) -> float:
        """Geodesic (shortest-path) distance in metres; inf when unreachable.

        Always read from ``b``'s tree (callers pass the goal as ``b``): the two trees of
        an undirected graph sum a path's edges in opposite orders and can part in the
        last bit, so reusing whichever tree an earlier query cached would make a score
        depend on the episodes scored before it.
        """
        self.require(a)
        return self._tree(b).get(a, math.inf)

    def distances_from(self, source: str) -> dict[str, float]:
        return self._tree(source)

    def shortest_path(self, a: str, b: str) -> list[str]:
        self._tree(a)
        try:
            return self._paths[a][b]
        except KeyError:
            self.require(b)
            raise DataError(f"scan {self.scan}: {b} is unreachable from {a}") from None

    def path_length(self, path: list[str]) -> float:
        """Sum of edge lengths along consecutive viewpoints (repeats count 0)."""
        return sum(self.edge_length(a, b) for a, b in zip(path, path[1:]) if a != b)

    def path_length_geodesic(self, path: list[str]) -> float:
        """Sum of geodesic distances between consecutive viewpoints, as the official
        evaluation measures a trajectory (equal to ``path_length`` along edges)."""
        return sum(self.distance(a, b) for a, b in zip(path, path[1:]) if a != b)


def _translation(pose: list[float]) -> tuple[float, float, float]:
    if not isinstance(pose, list) or len(pose) != 16:
        raise ValueError("'pose' is not a list of 16 numbers")
    values = (pose[3], pose[7], pose[11])
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
        raise ValueError(f"'pose' translation {list(values)!r} is not numeric")
    return tuple(float(v) for v in values)


def _rotation(pose: list[float]) -> tuple[tuple[float, ...], ...]:
    rows = (pose[0:3], pose[4:7], pose[8:11])
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for r in rows for v in r):
        raise ValueError("'pose' rotation is not numeric")
    return tuple(tuple(float(v) for v in r) for r in rows)


def parse_connectivity(scan: str, records: list[dict], source: str = "<memory>") -> NavGraph:
    """Build a NavGraph from the records of a connectivity file."""
    if not isinstance(records, list):
        raise DataError(f"{source}: expected a list of viewpoint records")
    positions: dict[str, tuple[float, float, float]] = {}
    rotations: dict[str, tuple[tuple[float, ...], ...]] = {}
    for i, rec in enumerate(records):
        try:
            if rec["included"]:
                positions[rec["image_id"]] = _translation(rec["pose"])
                rotations[rec["image_id"]] = _rotation(rec["pose"])
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise DataError(f"{source}: record {i} is malformed ({exc})") from None
    g = nx.Graph()
    g.add_nodes_from(positions)
    for i, rec in enumerate(records):
        a = rec["image_id"]
        if a not in positions:
            continue
        unobstructed = rec.get("unobstructed")
        if not isinstance(unobstructed, list) or len(unobstructed) != len(records):
            raise DataError(f"{source}: record {i} ({a}) has no 'unobstructed' list of length {len(records)}")
        for j, ok in enumerate(unobstructed):
            b = records[j]["image_id"]
            if ok and b in positions and a != b:
                g.add_edge(a, b, weight=math.dist(positions[a], positions[b]))
    return NavGraph(scan=scan, graph=g, positions=positions, rotations=rotations)


def load_connectivity(connectivity_dir: str | Path, scan: str) -> NavGraph:
    path = Path(connectivity_dir) / f"{scan}_connectivity.json"
    if not path.is_file():
        raise DataError(f"unknown scan {scan!r}: {path} does not exist")
    try:
        records = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: malformed JSON ({exc})") from None
    return parse_connectivity(scan, records, source=str(path))


class GraphStore:
    """Loads each scan's graph once, on first use, from a connectivity directory."""

    def __init__(self, connectivity_dir: str | Path):
        self.connectivity_dir = Path(connectivity_dir)
        if not self.connectivity_dir.is_dir():
            raise DataError(f"connectivity directory {self.connectivity_dir} does not exist")
        self._graphs: dict[str, NavGraph] = {}

    def __getitem__(self, scan: str) -> NavGraph:
        if scan not in self._graphs:
            self._graphs[scan] = load_connectivity(self.connectivity_dir, scan)
        return self._graphs[scan]

    def scans(self) -> list[str]:
        suffix = "_connectivity.json"
        return sorted(p.name[: -len(suffix)] for p in self.connectivity_dir.glob(f"*{suffix}"))
