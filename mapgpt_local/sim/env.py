"""An episode's navigation state with gymnasium's ``reset()`` / ``step()`` vocabulary."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Union

from ..errors import IllegalActionError
from .geometry import elevation_between, heading_between, normalize_angle, snap_heading, view_elevation, view_heading
from .graph import GraphStore, NavGraph
from .sweep import sweep_candidates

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

@dataclass(frozen=True)
class Route:
    """One action that walks along ``viewpoints`` (each a neighbour of the one before),
    as MapGPT's global actions do: every hop is in the trajectory, the whole walk
    counts as one of the episode's actions."""

    viewpoints: tuple[str, ...]


Action = Union[str, Route, _StopAction]


@dataclass(frozen=True)
class Neighbour:
    """A navigable viewpoint adjacent to the agent, in MatterSim terms.

    ``heading``/``elevation`` are the bearing toward the neighbour; ``rel_heading``
    is that bearing minus the agent's heading, normalised to (-pi, pi], positive to
    the right; ``view_index`` is the discretised view (0..35) the reference's sweep
    assigns it (see ``sweep.py``): its image, and the heading the agent faces after
    moving there.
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

    Neighbours are in the order of the reference's sweep over views 0..35
    (``sweep.py``): the same at a place whatever the agent's heading.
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
    moves to a neighbour (a viewpoint id), along a ``Route`` or stops (``Stop``).
    The episode is truncated after ``max_actions`` actions.

    Headings follow MatterSim with discretised views: the start heading snaps to
    the 30-degree grid, and a move first turns to the neighbour's view, so the
    agent then faces that view's heading and elevation.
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
        self.state = AgentState(episode.scan, episode.start, snap_heading(episode.heading), 0.0)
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
            for seen in sweep_candidates(here, {nb: graph.positions[nb] for nb in graph.neighbours(viewpoint)}):
                there = graph.positions[seen.viewpoint]
                rows.append((seen.viewpoint, heading_between(here, there), elevation_between(here, there),
                             graph.edge_length(viewpoint, seen.viewpoint), seen.view_index))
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
        hops = action.viewpoints if isinstance(action, Route) else (action,)
        if not hops:
            raise IllegalActionError(f"episode {self.episode.id}: an empty route")
        for hop in hops:
            self._move(hop)
        self.actions_taken += 1
        truncated = self.actions_taken >= self.max_actions
        self.done = truncated
        after = self.distance_to_goal()
        return self.observe(), before - after, False, truncated, {"distance_to_goal": after}

    def _move(self, viewpoint) -> None:
        s = self.state
        offered = {vp: ix for vp, _, _, _, ix in self._absolute_neighbours(s.scan, s.viewpoint)}
        if not isinstance(viewpoint, str) or viewpoint not in offered:
            raise IllegalActionError(
                f"episode {self.episode.id}: {viewpoint!r} is not a navigable neighbour of "
                f"{s.viewpoint} in scan {s.scan}"
            )
        view = offered[viewpoint]
        self.state = AgentState(s.scan, viewpoint, view_heading(view), view_elevation(view))
        self.trajectory.append((viewpoint, self.state.heading, self.state.elevation))
