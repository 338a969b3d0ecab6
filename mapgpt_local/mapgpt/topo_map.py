"""The online topological map MapGPT writes into its prompt."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import networkx as nx

from ..observe.views import ViewDescription
from ..sim.env import Observation


@dataclass
class TopologicalMap:
    """Places seen so far, numbered in order of first observation.

    - ``trajectory``: place ids visited in order (revisits repeat the id);
    - ``connections``: for each explored place, its neighbours as first observed
      there (connectivity is known only at explored places; revisits add nothing);
    - ``views``: the latest description of each place, as seen from where the
      agent last observed it;
    - ``positions``: place positions estimated from observed headings, elevations
      and distances, relative to the start (for the coordinate-map ablation).
    """

    viewpoints: list[str] = field(default_factory=list)
    place_of: dict[str, int] = field(default_factory=dict)
    trajectory: list[int] = field(default_factory=list)
    connections: dict[int, list[int]] = field(default_factory=dict)
    views: dict[int, ViewDescription] = field(default_factory=dict)
    positions: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    edge_lengths: dict[tuple[int, int], float] = field(default_factory=dict)
    accessible: list[int] = field(default_factory=list)

    def _place(self, viewpoint: str) -> int:
        if viewpoint not in self.place_of:
            self.place_of[viewpoint] = len(self.viewpoints)
            self.viewpoints.append(viewpoint)
        return self.place_of[viewpoint]

    def update(self, observation: Observation, views: dict[str, ViewDescription]) -> None:
        """Record arrival at the observation's place and what it shows."""
        here = self._place(observation.state.viewpoint)
        self.positions.setdefault(here, (0.0, 0.0, 0.0))
        self.trajectory.append(here)
        self.accessible = []
        x, y, z = self.positions[here]
        for n in observation.neighbours:
            pid = self._place(n.viewpoint)
            self.accessible.append(pid)
            self.views[pid] = views[n.viewpoint]
            horizontal = n.distance * math.cos(n.elevation)
            self.positions.setdefault(pid, (x + horizontal * math.sin(n.heading),
                                            y + horizontal * math.cos(n.heading),
                                            z + n.distance * math.sin(n.elevation)))
            self.edge_lengths[(here, pid)] = n.distance
        self.connections.setdefault(here, list(self.accessible))

    @property
    def current(self) -> int:
        return self.trajectory[-1]

    def explored(self) -> list[int]:
        """Distinct visited places in order of first visit."""
        return list(dict.fromkeys(self.trajectory))

    def ghost_places(self) -> list[int]:
        """Observed, never visited, and not accessible from the current place."""
        visited = set(self.trajectory)
        return [p for p in range(len(self.viewpoints)) if p not in visited and p not in self.accessible]

    def known_graph(self) -> nx.DiGraph:
        """Moves known to be possible: from each explored place to what it offered."""
        g = nx.DiGraph()
        for (a, b), length in self.edge_lengths.items():
            g.add_edge(a, b, weight=length)
        return g

    def route_to(self, place: int) -> list[int]:
        """Shortest known route from the current place to ``place``, through explored
        places only (the map knows nothing of the moves out of the others)."""
        explored = set(self.trajectory)
        g = self.known_graph()
        g = g.subgraph([p for p in g if p in explored or p == place])
        return nx.shortest_path(g, self.current, place, weight="weight")

    def pass_through(self, places: list[int]) -> None:
        """Record explored places walked through on a route, without a new observation."""
        self.trajectory.extend(places)
