"""The action options of a make-data row, read back from its prompt's text: the row
keeps the prompt the run rendered, not the options behind it."""

from __future__ import annotations

import ast
import re

from ..llm.base import OfferedOption

_OPTIONS_LINE = re.compile(r"^Action options \(step \d+\):(.*)$", re.M)
_OPTION_LINE = re.compile(r"^\s*[A-Z]\. ")


def prompt_options(user: str) -> list[str]:
    """The option texts (``A. stop``, ...) after a prompt's ``Action options (step t):``,
    in either layout (``--options-layout list``: a Python list on that line; ``lines``:
    one option per line to the end of the prompt)."""
    head = _OPTIONS_LINE.search(user)
    if head is None:
        raise ValueError("a prompt without its 'Action options (step t):' line")
    rest = head.group(1).strip()
    if rest.startswith("["):
        return list(ast.literal_eval(rest))
    return [line.strip() for line in user[head.end():].splitlines() if _OPTION_LINE.match(line)]


def prompt_offered(user: str) -> list[OfferedOption]:
    """The prompt's options (in order) as a policy reads them."""
    offered = []
    for option in prompt_options(user):
        label, text = (part.strip() for part in option.split(".", 1))
        offered.append(OfferedOption(label, "stop" if text == "stop" else "move", text))
    return offered


def row_user_prompt(row: dict) -> str:
    return next(m["content"] for m in row["messages"] if m["role"] == "user")


def row_offered(row: dict) -> list[OfferedOption]:
    """A row's options, read from its user prompt."""
    return prompt_offered(row_user_prompt(row))
