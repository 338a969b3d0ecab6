"""The Backend interface: a completion under an optional answer constraint."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

from ..decoding.constraint import AnswerConstraint


@dataclass(frozen=True)
class OfferedOption:
    """An option of the step, as a policy without a language model reads it."""

    label: str
    kind: str  # stop, move or global
    text: str
    place: int | None = None
    viewpoint: str | None = None  # where it leads (None for stop)


def stop_label(options) -> str | None:
    """The letter of the stop option among ``options`` (anything with ``label`` and
    ``kind``), or None where stopping is not offered."""
    return next((o.label for o in options if o.kind == "stop"), None)


@dataclass(frozen=True)
class StepView:
    """The facts of a step behind its prompt, for backends that are policies (rule,
    scripted): a language model reads only the prompt."""

    episode_id: str
    instruction: str
    options: tuple[OfferedOption, ...]
    visited_places: tuple[int, ...] = ()
    scan: str = ""
    viewpoint: str = ""  # where the agent stands


@dataclass(frozen=True)
class CompletionRequest:
    """One model call.

    ``images`` are ``(label, path)`` pairs in prompt order (one-stage system);
    ``constraint`` is None for unconstrained decoding; ``stop_label`` is the stop
    option's letter where the step offers stop; ``step`` is the step behind the
    prompt (for policy backends only).
    """

    system: str
    user: str
    constraint: AnswerConstraint | None
    images: tuple[tuple[str, Path], ...] = ()
    max_tokens: int = 256
    temperature: float = 0.0
    seed: int = 0
    stop_label: str | None = None
    step: StepView | None = field(default=None, compare=False)

    @property
    def option_labels(self) -> tuple[str, ...]:
        """The option letters on offer (from the constraint, or the step when unconstrained)."""
        if self.constraint is not None:
            return self.constraint.labels
        return tuple(o.label for o in self.step.options) if self.step else ()

    def token_budget(self, prompt_tokens: int = 0, context_size: int | None = None) -> int:
        """Tokens the answer may take: at least the constraint's worst case (so a
        constrained answer is never cut off), never past the context."""
        budget = self.constraint.token_budget(self.max_tokens) if self.constraint else self.max_tokens
        return budget if context_size is None else min(budget, context_size - prompt_tokens)


@dataclass(frozen=True)
class Completion:
    """A model's answer with its accounting.

    ``cached_tokens`` are prompt tokens served from a cache (KV reuse);
    ``prefill_seconds`` is the part of ``seconds`` spent evaluating the prompt;
    ``option_scores`` maps option letters to their probability at ``Action:``.
    """

    text: str
    tokens_in: int
    tokens_out: int
    seconds: float
    cached_tokens: int = 0
    option_scores: dict[str, float] | None = None
    stop_reason: str = "stop"
    prefill_seconds: float = 0.0


@dataclass(frozen=True)
class Capabilities:
    """What a backend can do, declared rather than probed.

    ``in_flight``: sequences its one loaded model decodes at once (``siblings()``
    gives the others); ``parallel``: whether several episodes may be in flight at
    all (each on a sibling, or else on a backend of its own); ``images``: it takes
    images (one-stage); ``option_scores``: it sees the logits at ``Action:``."""

    in_flight: int = 1
    parallel: bool = True
    images: bool = False
    option_scores: bool = False
    token_unit: str = "tokens"  # what its tokens_in / tokens_out count: "words" for the policy backends


@runtime_checkable
class Backend(Protocol):
    name: str
    model: str
    context_size: int
    capabilities: Capabilities

    def identity(self) -> dict:
        """What this backend adds to a run's identity (``config.json``) once loaded."""
        ...

    def siblings(self) -> list["Backend"]:
        """Backends on the same loaded model for the other episodes in flight (may be none)."""
        ...

    def count_tokens(self, text: str) -> int: ...

    def prompt_tokens(self, system: str, user: str, images: tuple[tuple[str, Path], ...] = ()) -> int:
        """Prompt positions these messages and images take as this backend sends them
        (its chat template or layout, special tokens and image positions included)."""
        ...

    def count_image_tokens(self, images: tuple[tuple[str, Path], ...]) -> int:
        """Prompt positions these images take (0 for a backend without images)."""
        ...

    def complete(self, request: CompletionRequest) -> Completion: ...
