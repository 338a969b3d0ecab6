"""The Episode record: one instruction with its ground-truth path."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Episode:
    """One instruction to follow.

    ``task`` is ``"r2r"`` (success: stop within 3 m of ``goal``) or ``"reverie"``
    (success: stop at one of ``goal_viewpoints``, the places that see object ``obj_id``).
    """

    id: str
    task: str
    scan: str
    path_id: int | str
    instruction: str
    path: tuple[str, ...]
    heading: float
    obj_id: str | None = None
    goal_viewpoints: frozenset[str] = field(default_factory=frozenset)

    @property
    def start(self) -> str:
        return self.path[0]

    @property
    def goal(self) -> str:
        return self.path[-1]
