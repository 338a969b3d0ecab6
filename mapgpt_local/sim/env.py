"""An episode's navigation state with gymnasium's ``reset()`` / ``step()`` vocabulary."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Union

from ..errors import IllegalActionError
from .geometry import elevation_between, heading_between, normalize_angle, view_index
from .graph import GraphStore, NavGraph

if TYPE_CHECKING:
    from ..data.episodes import Episode


class _StopAction:
    _instance = None

    def __new__(cls):
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "Stop"


Stop = _StopAction()
"""The stop action: ``env.step(Stop)`` ends the episode where the agent stands."""

Action = Union[str, _StopAction]


@dataclass(frozen=True)
class Neighbour:
    """A navigable viewpoint adjacent to the agent, in MatterSim terms.

    ``rel_heading`` is normalised to (-pi, pi], positive to the right;
    ``view_index`` is the discretised view (0..35) nearest to the neighbour.
    """

    viewpoint: str
    rel_heading: float
    rel_elevation: float
    distance: float
    heading: float
    elevation: float
    view_index: int


@dataclass(frozen=True)
class AgentState:
    scan: str
    viewpoint: str
    heading: float
    elevation: float = 0.0


@dataclass(frozen=True)
class Observation:
    """What the simulator reports after ``reset`` or ``step``.

    Neighbours are ordered by nearest view index (sweeping views 0..35 as the
    reference implementation does), then by distance.
    """

    state: AgentState
    neighbours: tuple[Neighbour, ...]
    step: int

    def neighbour(self, viewpoint: str) -> Neighbour:
        for n in self.neighbours:
            if n.viewpoint == viewpoint:
                return n
        raise KeyError(viewpoint)


@dataclass
class NavEnv:
    """Discrete navigation over a set of scans.

    ``reset(episode)`` places the agent at the episode's start; ``step(action)``
    moves to a neighbour (a viewpoint id) or stops (``Stop``). The episode is
    truncated after ``max_actions`` moves.
    """

    graphs: GraphStore
    max_actions: int = 15
    episode: "Episode | None" = field(default=None, init=False)
    state: AgentState | None = field(default=None, init=False)
    trajectory: list[tuple[str, float, float]] = field(default_factory=list, init=False)
    actions_taken: int = field(default=0, init=False)
    done: bool = field(default=False, init=False)
    _absolute: dict[tuple[str, str], list[tuple[str, float, float, float, int]]] = field(
        default_factory=dict, init=False, repr=False
    )

    @property
    def graph(self) -> NavGraph:
        assert self.state is not None, "call reset() first"
        return self.graphs[self.state.scan]

    def reset(self, episode: "Episode") -> Observation:
        graph = self.graphs[episode.scan]
        graph.require(episode.start)
        self.episode = episode
        self.state = AgentState(episode.scan, episode.start, episode.heading % math.tau, 0.0)
        self.trajectory = [(self.state.viewpoint, self.state.heading, self.state.elevation)]
        self.actions_taken = 0
        self.done = False
        return self.observe()

    def _absolute_neighbours(self, scan: str, viewpoint: str):
        key = (scan, viewpoint)
        if key not in self._absolute:
            graph = self.graphs[scan]
            here = graph.positions[viewpoint]
            rows = []
            for nb in graph.neighbours(viewpoint):
                there = graph.positions[nb]
                h = heading_between(here, there)
                e = elevation_between(here, there)
                rows.append((nb, h, e, graph.edge_length(viewpoint, nb), view_index(h, e)))
            rows.sort(key=lambda r: (r[4], r[3], r[0]))
            self._absolute[key] = rows
        return self._absolute[key]

    def observe(self) -> Observation:
        s = self.state
        assert s is not None, "call reset() first"
        neighbours = tuple(
            Neighbour(
                viewpoint=vp,
                rel_heading=normalize_angle(h - s.heading),
                rel_elevation=e - s.elevation,
                distance=d,
                heading=h,
                elevation=e,
                view_index=ix,
            )
            for vp, h, e, d, ix in self._absolute_neighbours(s.scan, s.viewpoint)
        )
        return Observation(state=s, neighbours=neighbours, step=self.actions_taken)

    def distance_to_goal(self) -> float:
        assert self.episode is not None and self.state is not None
        return self.graph.distance(self.state.viewpoint, self.episode.goal)

    def step(self, action: Action) -> tuple[Observation, float, bool, bool, dict]:
        """Apply an action; returns ``(observation, reward, terminated, truncated, info)``.

        The reward is the decrease in geodesic distance to the episode's goal.
        """
        if self.state is None or self.episode is None:
            raise IllegalActionError("step() before reset()")
        if self.done:
            raise IllegalActionError(f"episode {self.episode.id}: step() after the episode ended")
        before = self.distance_to_goal()
        if action is Stop:
            self.done = True
            obs = self.observe()
            return obs, 0.0, True, False, {"distance_to_goal": before}
        if not isinstance(action, str) or not self.graph.has_edge(self.state.viewpoint, action):
            raise IllegalActionError(
                f"episode {self.episode.id}: {action!r} is not a navigable neighbour of "
                f"{self.state.viewpoint} in scan {self.state.scan}"
            )
        here = self.graph.positions[self.state.viewpoint]
        there = self.graph.positions[action]
        self.state = AgentState(self.state.scan, action, heading_between(here, there), 0.0)
        self.trajectory.append((action, self.state.heading, self.state.elevation))
        self.actions_taken += 1
        truncated = self.actions_taken >= self.max_actions
        self.done = truncated
        after = self.distance_to_goal()
        return self.observe(), before - after, False, truncated, {"distance_to_goal": after}
