"""The typed record of one MapGPT decision, as written to ``episodes/<id>.json``.

The runner writes it, ``replay`` and the run summary read it: one dataclass, so a
field cannot be written under one name and read under another.
"""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields

from .render import ActionOption


@dataclass(frozen=True)
class OptionRecord:
    """One lettered option as offered: ``kind`` is ``stop``, ``move`` or ``global``;
    ``view_index`` is the view the reference's sweep assigned a neighbour (None for
    stop and global options)."""

    label: str
    kind: str
    text: str
    viewpoint: str | None = None
    view_index: int | None = None
    place: int | None = None

    @classmethod
    def of(cls, option: ActionOption) -> "OptionRecord":
        return cls(option.label, option.kind, option.text, option.viewpoint, option.view_index, option.place)


@dataclass
class StepRecord:
    """One decision: where the agent stood and faced (radians, MatterSim's
    convention), what it was offered and shown, what the model answered and what the
    agent did. ``fallback`` names what an unparseable answer was turned into;
    ``route`` lists the viewpoints a global action walked through."""

    step: int
    viewpoint: str
    heading: float
    elevation: float
    options: list[OptionRecord]
    prompt: str
    images: list[str]
    raw: str
    parsed: dict
    parse_error: str | None
    action: dict
    tokens_in: int = 0
    tokens_out: int = 0
    cached_tokens: int = 0
    seconds: float = 0.0
    option_scores: dict | None = None
    stop_reason: str = "stop"
    shrunk: list[str] = field(default_factory=list)
    fallback: str | None = None
    route: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "StepRecord":
        known = {f.name for f in fields(cls)}
        missing = [f.name for f in fields(cls)
                   if f.name not in data and f.default is MISSING and f.default_factory is MISSING]
        values = {k: v for k, v in data.items() if k in known}
        values["options"] = [OptionRecord(**o) for o in data.get("options", [])]
        if missing:
            raise KeyError(f"step record lacks {', '.join(missing)}")
        return cls(**values)
