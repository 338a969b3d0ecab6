"""Reading a model's answer: ``Thought / Distance / New Planning / Action`` or its JSON form."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

FIELDS = {"thought": "thought", "distance": "distance", "new planning": "planning", "planning": "planning", "action": "action"}
_KEY = re.compile(
    r"^[\s>#*_-]*(thought|distance|new\s+planning|planning|action)[\s*_]*:[\s*_]*",
    re.IGNORECASE | re.MULTILINE,
)
_LETTER = re.compile(r"^[\s*_\"'(\[]*([A-Za-z])(?![A-Za-z])")


@dataclass(frozen=True)
class ParsedAnswer:
    thought: str = ""
    distance: str = ""
    planning: str = ""
    action: str | None = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def _letter(value: str, labels: list[str]) -> tuple[str | None, str | None]:
    m = _LETTER.match(value)
    if not m:
        return None, f"no option letter in Action {value.strip()[:40]!r}"
    letter = m.group(1).upper()
    if letter not in labels:
        return None, f"Action {letter} is not one of the options {''.join(labels)}"
    return letter, None


def parse_text(text: str, labels: list[str]) -> ParsedAnswer:
    matches = list(_KEY.finditer(text))
    fields: dict[str, str] = {}
    for m, nxt in zip(matches, matches[1:] + [None]):
        key = FIELDS[re.sub(r"\s+", " ", m.group(1).lower())]
        value = text[m.end(): nxt.start() if nxt else len(text)].strip().strip("*_").strip()
        fields.setdefault(key, value)
    if "action" not in fields:
        return ParsedAnswer(fields.get("thought", ""), fields.get("distance", ""), fields.get("planning", ""),
                            None, "no 'Action:' field")
    letter, error = _letter(fields["action"], labels)
    return ParsedAnswer(fields.get("thought", ""), fields.get("distance", ""), fields.get("planning", ""), letter, error)


def parse_json(text: str, labels: list[str]) -> ParsedAnswer:
    start, end = text.find("{"), text.rfind("}")
    if start < 0 or end <= start:
        return ParsedAnswer(error="no JSON object in the answer")
    try:
        obj = json.loads(text[start: end + 1])
    except json.JSONDecodeError as exc:
        return ParsedAnswer(error=f"invalid JSON ({exc.msg})")
    if not isinstance(obj, dict):
        return ParsedAnswer(error="the JSON answer is not an object")
    fields = {FIELDS[k.lower().replace("_", " ").strip()]: str(v) for k, v in obj.items()
              if k.lower().replace("_", " ").strip() in FIELDS}
    if "action" not in fields:
        return ParsedAnswer(fields.get("thought", ""), fields.get("distance", ""), fields.get("planning", ""),
                            None, "no 'Action' field in the JSON answer")
    letter, error = _letter(fields["action"], labels)
    return ParsedAnswer(fields.get("thought", ""), fields.get("distance", ""), fields.get("planning", ""), letter, error)


def parse_answer(text: str, labels: list[str], response_format: str = "text") -> ParsedAnswer:
    """Parse an answer; ``labels`` are the current option letters. Falls back to the
    other format when the requested one finds no action (models mix them up)."""
    first, second = (parse_json, parse_text) if response_format == "json" else (parse_text, parse_json)
    answer = first(text, labels)
    if answer.action is None:
        other = second(text, labels)
        if other.action is not None:
            return other
    return answer
