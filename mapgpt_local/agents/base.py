"""The agent interface every navigator implements."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from ..data.episodes import Episode
from ..sim.env import Action, Observation
from ..sim.graph import NavGraph


@runtime_checkable
class Agent(Protocol):
    """``reset`` at the start of each episode, then ``act`` once per simulator step.

    ``graph`` is the scan's full navigation graph: privileged baselines (oracle,
    shortest) use it; MapGPT does not look at it.
    """

    name: str

    def reset(self, episode: Episode, graph: NavGraph) -> None: ...

    def act(self, observation: Observation) -> Action: ...

    def episode_record(self) -> dict:
        """Extra per-episode data for ``preds.jsonl`` (may be empty)."""
        ...
