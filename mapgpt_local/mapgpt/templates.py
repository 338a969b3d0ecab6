"""Loading and filling the prompt template files (syntax in prompts/README.md)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import MapGPTError
from ..resources import resource_dir

TEMPLATE_FILES = ("task_r2r.txt", "task_reverie.txt", "step.txt")


@dataclass(frozen=True)
class PromptTemplates:
    task_r2r: str
    task_reverie: str
    step: str
    source: Path

    @classmethod
    def load(cls, directory: str | Path | None = None) -> "PromptTemplates":
        root = Path(directory) if directory else resource_dir("prompts")
        texts = {}
        for name in TEMPLATE_FILES:
            path = root / name
            if not path.is_file():
                raise MapGPTError(f"prompt template {path} is missing (a prompts folder needs {', '.join(TEMPLATE_FILES)})")
            texts[name[:-4]] = path.read_text()
        return cls(source=root, **texts)

    def task(self, task: str) -> str:
        return self.task_reverie if task == "reverie" else self.task_r2r
