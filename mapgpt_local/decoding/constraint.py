"""The per-step answer constraint and its renderings (GBNF, regex, JSON schema, Lark)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..templating import fill
from ..resources import resource_dir


@dataclass(frozen=True)
class AnswerConstraint:
    """What a valid answer looks like at this step.

    ``labels`` are the option letters on offer (stop's ``A`` only when stop is);
    ``*_chars`` bound the free-text fields.
    """

    labels: tuple[str, ...]
    planning: bool = True
    response_format: str = "text"
    thought_chars: int = 300
    distance_chars: int = 40
    planning_chars: int = 300

    def _values(self, actions: str) -> dict[str, str]:
        return {
            "actions": actions,
            "thought_chars": str(self.thought_chars),
            "distance_chars": str(self.distance_chars),
            "planning_chars": str(self.planning_chars),
        }

    @property
    def max_answer_tokens(self) -> int:
        """A token budget no answer of this shape can exceed, so a constrained answer
        is never cut off by the generation limit: the grammars admit only printable
        ASCII in free text (one byte a character), every token is at least one byte
        (byte-fallback vocabularies spend a token per byte), and 64 covers the field
        names and separators."""
        return self.thought_chars + self.distance_chars + self.planning_chars + 64

    def token_budget(self, requested: int) -> int:
        return max(requested, self.max_answer_tokens)

    @property
    def tags(self) -> set[str]:
        return {"planning"} if self.planning else set()


def _template(name: str, grammar_dir: Path | None) -> tuple[str, str]:
    path = (Path(grammar_dir) if grammar_dir else resource_dir("grammars")) / name
    return path.read_text(), str(path)


def render_gbnf(c: AnswerConstraint, grammar_dir: Path | None = None) -> str:
    """The step's GBNF: ``answer.gbnf``, or ``answer_json.gbnf`` for JSON answers
    (llama.cpp's own schema converter drops ``maxLength`` next to a ``pattern``)."""
    text, src = _template("answer_json.gbnf" if c.response_format == "json" else "answer.gbnf", grammar_dir)
    return fill(text, c.tags, c._values(" | ".join(f'"{l}"' for l in c.labels)), src) + "\n"


def render_regex(c: AnswerConstraint, grammar_dir: Path | None = None) -> str:
    text, src = _template("answer.regex", grammar_dir)
    return fill(text, c.tags, c._values("|".join(c.labels)), src).replace("\n", "")


def render_json_schema(c: AnswerConstraint, grammar_dir: Path | None = None) -> dict:
    text, src = _template("answer.schema.json", grammar_dir)
    return json.loads(fill(text, c.tags, c._values(", ".join(f'"{l}"' for l in c.labels)), src))


def render_lark(c: AnswerConstraint, grammar_dir: Path | None = None) -> str:
    """The llguidance grammar for this step: the GBNF (or the JSON schema) converted."""
    import llguidance

    if c.response_format == "json":
        schema = render_json_schema(c, grammar_dir)
        # compact separators: free whitespace lets a small model pad until the token limit
        schema["x-guidance"] = {"whitespace_flexible": False, "key_separator": ": ", "item_separator": ", "}
        return llguidance.grammar_from("json_schema", json.dumps(schema))
    return llguidance.grammar_from("gbnf", render_gbnf(c, grammar_dir))
