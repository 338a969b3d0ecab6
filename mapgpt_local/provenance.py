"""Which code made a result: the commit of the source checkout, and whether its
tree had changes. Each run records it, and each finished episode too, so a table
can say which code made every row; a training keeps the changes themselves."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

from . import __version__

_SOURCE = Path(__file__).resolve().parent

# the folder where kept runs and trainings write their results: what a run writes
# there while it runs (its episodes, a training's checkpoint) is output, not code,
# so it neither marks the code as changed nor goes into a training's patch
RESULTS = "eval/results"
_CODE_PATHS = (":(top)", f":(top,exclude){RESULTS}")


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """``{"version", "commit", "dirty"}``; commit and dirty are None outside a git
    checkout (an installed wheel). ``dirty`` counts tracked files only."""
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(_SOURCE), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "--short=12", "HEAD")
    changes = git("status", "--porcelain", "--untracked-files=no", "--", *_CODE_PATHS) if commit else None
    return {"version": __version__, "commit": commit, "dirty": bool(changes) if changes is not None else None}


def library_versions(names: tuple[str, ...]) -> dict:
    """The installed version of each distribution (None where it is not installed):
    a training's floats depend on them, so the same command on another torch can end
    with another adapter."""
    from importlib import metadata

    versions = {}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def describe(code: dict | None) -> str:
    """``0aca0f0c1b2d`` or ``0aca0f0c1b2d+changes``; ``unknown`` when not recorded."""
    if not code or not code.get("commit"):
        return "unknown"
    return code["commit"] + ("+changes" if code.get("dirty") else "")


# what a training's code may read besides the package: a change there changes the adapter
_SOURCE_FOLDERS = ("mapgpt_local", "prompts", "grammars")


def code_changes(root: Path | None = None) -> str:
    """The checkout's uncommitted changes to the code, as one patch against its
    commit: tracked files' changes outside the results folder, and untracked files
    of the package, prompts and grammars as new files. Empty for a clean checkout or
    outside git."""
    root = root or _SOURCE.parent

    def git(*args: str) -> str:
        try:
            done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return ""
        # `git diff --no-index` exits 1 when the files differ, which is the point
        return done.stdout if done.returncode in (0, 1) else ""

    if not git("rev-parse", "HEAD"):
        return ""
    patch = git("diff", "--binary", "HEAD", "--", *_CODE_PATHS)
    for name in git("ls-files", "--others", "--exclude-standard", "--", *_SOURCE_FOLDERS).splitlines():
        patch += git("diff", "--binary", "--no-index", "--", "/dev/null", name)
    return patch


def record_code(folder: Path, stem: str = "code") -> dict:
    """``code_version()``, and where the checkout had changes, the patch that makes
    its commit into the code that ran, written into ``folder`` (``<stem>-<sha>.diff``)
    and named in the record: so a result made on a changed tree can be made again."""
    import hashlib

    code = {**code_version(), "dirty": False}
    patch = code_changes()
    if patch:
        digest = hashlib.sha256(patch.encode()).hexdigest()
        name = f"{stem}-{digest[:12]}.diff"
        folder.mkdir(parents=True, exist_ok=True)
        if not (folder / name).is_file():
            tmp = folder / (name + ".tmp")
            tmp.write_text(patch)
            tmp.replace(folder / name)
        code.update(dirty=True, diff=name, diff_sha256=digest)
    return code
