"""The per-step answer constraint and its renderings (GBNF, regex, JSON schema, Lark)."""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import MapGPTError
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

    def __post_init__(self):
        if not self.labels or not all(isinstance(l, str) and len(l) == 1 and "A" <= l <= "Z" for l in self.labels):
            raise MapGPTError(f"answer constraint: option labels must be capital letters, not {self.labels!r}")
        for name in ("thought_chars", "distance_chars", "planning_chars"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 100_000:
                raise MapGPTError(f"answer constraint: {name} must be an integer from 1 to 100000, not {value!r}")
        if self.response_format not in ("text", "json"):
            raise MapGPTError(f"answer constraint: unknown response format {self.response_format!r}")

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

    def field_end(self, text: str) -> str | None:
        """The character that must end the free-text field open at the end of
        ``text`` once it has reached its bound (newline, or the closing quote of a
        JSON answer); None within bounds or outside a field. For engines whose
        grammar cannot carry the bounds (outlines-core's regex)."""
        json_mode = self.response_format == "json"
        field = open_field(text, json_mode)
        if field is None:
            return None
        name, value = field
        bound = {"thought": self.thought_chars, "distance": self.distance_chars, "planning": self.planning_chars}[name]
        return None if len(value) < bound else ('"' if json_mode else "\n")


# The action rule, for answers no grammar shapes: an answer ends at its action
# line, and the option scores are read where the action letter goes.
_ANSWER_DONE = re.compile(r"Action\W{0,6}\s*[A-Za-z](?![A-Za-z])")
_ACTION_SLOT = re.compile(r"(Action:\s?|\"Action\":\s*\")$")


def answer_finished(text: str) -> bool:
    """Unconstrained text: stop once an ``Action: X`` has been written."""
    return _ANSWER_DONE.search(text.rsplit("\n", 1)[-1]) is not None


def at_action_slot(text: str) -> bool:
    """True when the next token is the action letter (``Action: `` just written)."""
    return _ACTION_SLOT.search(text) is not None


_FIELD_START = {
    False: re.compile(r"(Thought|Distance|New Planning): "),
    True: re.compile(r'"(Thought|New Planning)"\s*:\s*"'),
}
_FIELD_NAMES = {"Thought": "thought", "Distance": "distance", "New Planning": "planning"}


def open_field(text: str, json_mode: bool) -> tuple[str, str] | None:
    """The free-text field being written at the end of ``text``, and its value so far."""
    starts = list(_FIELD_START[json_mode].finditer(text))
    if not starts:
        return None
    last = starts[-1]
    value = text[last.end():]
    closed = re.search(r'(?<!\\)"', value) if json_mode else "\n" in value
    return None if closed else (_FIELD_NAMES[last.group(1)], value)


GRAMMAR_FILES = ("answer.gbnf", "answer_json.gbnf", "answer.regex", "answer.schema.json")


def _template(name: str, grammar_dir: Path | None) -> tuple[str, str]:
    path = (Path(grammar_dir) if grammar_dir else resource_dir("grammars")) / name
    if not path.is_file():
        raise MapGPTError(f"grammar template {path} is missing (a grammars folder needs {', '.join(GRAMMAR_FILES)})")
    return path.read_text(), str(path)


@functools.lru_cache(maxsize=256)
def check_gbnf(text: str, source: str) -> str:
    """``text`` when it is a valid GBNF grammar; else a MapGPTError naming ``source``.

    llama.cpp's own GBNF parser crashes (or grows without bound) on some bad
    grammars, so every grammar is parsed by llguidance's first."""
    try:
        import llguidance
    except ImportError:
        raise MapGPTError("checking a GBNF grammar needs llguidance (pip install llguidance)") from None
    try:
        error = llguidance.LLMatcher.validate_grammar(llguidance.grammar_from("gbnf", text))
    except Exception as exc:  # the converter raises ValueError, and plain Exception for unknown rules
        error = str(exc)
    if error:
        raise MapGPTError(f"{source}: not a valid grammar: {error.strip().splitlines()[0]}")
    return text


def render_gbnf(c: AnswerConstraint, grammar_dir: Path | None = None) -> str:
    """The step's GBNF: ``answer.gbnf``, or ``answer_json.gbnf`` for JSON answers
    (llama.cpp's own schema converter drops ``maxLength`` next to a ``pattern``)."""
    text, src = _template("answer_json.gbnf" if c.response_format == "json" else "answer.gbnf", grammar_dir)
    return fill(text, c.tags, c._values(" | ".join(f'"{l}"' for l in c.labels)), src) + "\n"


def render_checked_gbnf(c: AnswerConstraint, grammar_dir: Path | None = None) -> str:
    """``render_gbnf``, validated before it may reach llama.cpp's parser."""
    name = "answer_json.gbnf" if c.response_format == "json" else "answer.gbnf"
    return check_gbnf(render_gbnf(c, grammar_dir), str((Path(grammar_dir) if grammar_dir else resource_dir("grammars")) / name))


def render_regex(c: AnswerConstraint, grammar_dir: Path | None = None) -> str:
    text, src = _template("answer.regex", grammar_dir)
    regex = fill(text, c.tags, c._values("|".join(c.labels)), src).replace("\n", "")
    try:
        re.compile(regex)
    except re.error as exc:
        raise MapGPTError(f"{src}: not a valid regular expression once filled: {exc}") from None
    return regex


def render_json_schema(c: AnswerConstraint, grammar_dir: Path | None = None) -> dict:
    text, src = _template("answer.schema.json", grammar_dir)
    try:
        return json.loads(fill(text, c.tags, c._values(", ".join(f'"{l}"' for l in c.labels)), src))
    except json.JSONDecodeError as exc:
        raise MapGPTError(f"{src}: not valid JSON once filled ({exc})") from None


def render_lark(c: AnswerConstraint, grammar_dir: Path | None = None) -> str:
    """The llguidance grammar for this step: the GBNF (or the JSON schema) converted."""
    import llguidance

    if c.response_format == "json":
        schema = render_json_schema(c, grammar_dir)
        # compact separators: free whitespace lets a small model pad until the token limit
        schema["x-guidance"] = {"whitespace_flexible": False, "key_separator": ": ", "item_separator": ", "}
        return llguidance.grammar_from("json_schema", json.dumps(schema))
    return llguidance.grammar_from("gbnf", render_checked_gbnf(c, grammar_dir))
