"""Where the user-editable resource folders (prompts/, grammars/, models/) live.

In a source checkout (``pip install -e .``) they are the top-level folders of the
repository; a wheel carries copies under ``mapgpt_local/_resources/``.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def resource_dir(name: str) -> Path:
    # the packaged copy first: in site-packages the parent folder is shared with other packages
    for candidate in (_PACKAGE / "_resources" / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"resource folder {name!r} not found next to {_PACKAGE}")
