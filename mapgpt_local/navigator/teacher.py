"""A policy backend that labels every state with the expert's answer.

The MapGPT agent drives it exactly as it drives a model (same prompt files,
renderers, fitting and parsing), so each labelled prompt is the one ``run`` would
send in that state. Which answer is *executed* is a separate choice: the expert's,
a seeded detour (an off-path state to recover from), a student model's (DAgger), or
an option forced from outside (the ablation variants replaying the main variant's
states).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path

from ..data.episodes import Episode
from ..errors import MapGPTError
from ..llm.base import Backend, Capabilities, Completion, CompletionRequest, OfferedOption
from ..sim.graph import GraphStore
from .expert import expert_answer, expert_option, render_answer

STOP = "stop"  # the value of ``force`` that forces the stop option


@dataclass(frozen=True)
class LabelledState:
    system: str
    user: str
    target: str
    images: tuple[str, ...]
    executed: str  # expert, detour, student or forced
    labels: tuple[str, ...]  # the option letters on offer
    executed_answer: str  # the answer the agent acted on (the target when the expert acted)


@dataclass
class TeacherBackend:
    """``sizer``: the model the data is for; its tokenizer and context decide how a
    prompt is fitted, as in that model's run. ``detour``: the chance of executing a
    seeded non-expert move instead (labels stay the expert's); ``student`` with
    ``beta``: the chance the expert acts, the student model otherwise."""

    graphs: GraphStore
    episodes: dict[str, Episode]
    sizer: Backend
    response_format: str = "text"
    planning: bool = True
    use_map: bool = True
    thought_chars: int = 1000
    planning_chars: int = 600
    thought_style: str = "full"
    plan_style: str = "next"
    detour: float = 0.0
    student: Backend | None = None
    beta: float = 1.0
    seed: int = 0
    force: str | None = None
    name: str = "expert"
    labelled: list[LabelledState] = field(default_factory=list, init=False)

    @property
    def model(self) -> str:
        return self.sizer.model

    @property
    def context_size(self) -> int:
        return self.sizer.context_size

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(parallel=False, token_unit=self.sizer.capabilities.token_unit)

    def identity(self) -> dict:
        return {}

    def siblings(self) -> list:
        return []

    def count_tokens(self, text: str) -> int:
        return self.sizer.count_tokens(text)

    def prompt_tokens(self, system: str, user: str, images=()) -> int:
        return self.sizer.prompt_tokens(system, user, images)

    def count_image_tokens(self, images) -> int:
        return self.sizer.count_image_tokens(images)

    def _render(self, answer) -> str:
        return render_answer(answer, response_format=self.response_format, planning=self.planning)

    def complete(self, request: CompletionRequest) -> Completion:
        step = request.step
        if step is None or not step.viewpoint:
            raise MapGPTError("the expert needs the step behind the prompt (the agent's StepView)")
        episode = self.episodes.get(step.episode_id)
        if episode is None:
            raise MapGPTError(f"the expert has no episode {step.episode_id!r}")
        graph = self.graphs[step.scan]
        bounds = dict(use_map=self.use_map, thought_chars=self.thought_chars, planning_chars=self.planning_chars,
                      thought_style=self.thought_style, plan_style=self.plan_style)
        target = self._render(expert_answer(graph, episode, step.viewpoint, step.options, **bounds))
        rng = random.Random(f"{self.seed}:{episode.id}:{request.seed}")
        executed, text = "expert", target
        if self.force is not None:
            chosen = _forced(step.options, self.force, episode.id)
            executed = "forced"
            text = self._render(expert_answer(graph, episode, step.viewpoint, step.options, chosen, **bounds))
        elif self.student is not None and rng.random() >= self.beta:
            executed, text = "student", self.student.complete(request).text
        elif self.detour > 0 and rng.random() < self.detour:
            best = expert_option(graph, episode, step.viewpoint, step.options)
            others = [o for o in step.options if o.kind != "stop" and o.label != best.label]
            if others:
                chosen = rng.choice(others)
                executed = "detour"
                text = self._render(expert_answer(graph, episode, step.viewpoint, step.options, chosen, **bounds))
        self.labelled.append(LabelledState(request.system, request.user, target,
                                           tuple(str(p) for _, p in request.images), executed,
                                           tuple(o.label for o in step.options), text))
        return Completion(text, 0, 0, 0.0)


def _forced(options: tuple[OfferedOption, ...], force: str, episode_id: str) -> OfferedOption:
    for o in options:
        if (force == STOP and o.kind == "stop") or (force != STOP and o.kind == "move" and o.viewpoint == force):
            return o
    raise MapGPTError(f"episode {episode_id}: the replayed action {force!r} is not among this variant's options")


def forbidden_scans(data) -> set[str]:
    """The scans of every val-unseen split in ``data`` (never to appear in training data)."""
    from ..data.datasets import load_split

    scans: set[str] = set()
    for task in ("r2r", "reverie"):
        path: Path = data.split_file(task, "val_unseen")
        if path.is_file():
            scans |= {ep.scan for ep in load_split(data, task, "val_unseen")}
    return scans
