"""Turning (system, user) messages into the text a model is prompted with."""

from __future__ import annotations

from pathlib import Path

from ..resources import resource_dir
from ..templating import fill


def completion_text(system: str, user: str, layout_file: Path | None = None) -> str:
    """The plain layout for models without a chat template (prompts/completion_layout.txt)."""
    path = Path(layout_file) if layout_file else resource_dir("prompts") / "completion_layout.txt"
    return fill(path.read_text(), set(), {"system": system, "user": user}, str(path)).rstrip(" ") + "\n"


def messages(system: str, user: str) -> list[dict]:
    return [{"role": "system", "content": system}, {"role": "user", "content": user}]
