"""Paths as a record keeps them, so that a run's ``config.json``, a training record
or a results table reads the same on every machine.

A file inside the repository (or inside an installed package's copy of its
``models/``, ``prompts/`` and ``grammars/``) is written relative to it, with
``/`` separators; any other file as ``<outside the repository>/NAME``: what it
holds is told by the digest recorded beside it, never by where it lay.
"""

from __future__ import annotations

from pathlib import Path

from .errors import DataError

OUTSIDE = "<outside the repository>"
_PACKAGE = Path(__file__).resolve().parent


def repository_root() -> Path | None:
    """The source checkout this package runs from, or None for an installed wheel."""
    root = _PACKAGE.parent
    return root if (root / "pyproject.toml").is_file() else None


def _roots() -> list[tuple[Path, str]]:
    """Folders whose files a record names relatively, each with the prefix it gets."""
    if repository_root() is not None:
        return [(repository_root(), "")]
    # an installed wheel: its copies of models/, prompts/, grammars/, and the package itself
    return [(_PACKAGE / "_resources", ""), (_PACKAGE, "mapgpt_local/")]


def portable_path(path: str | Path | None) -> str | None:
    """``models/gemma3-270m-nav/adapter.gguf`` for a file of the repository,
    ``<outside the repository>/vln-data`` for one elsewhere; strings already in
    either form are returned as they are."""
    if path is None:
        return None
    text = str(path)
    if text.startswith(OUTSIDE) or not Path(text).is_absolute() and not Path(text).exists():
        return text.replace("\\", "/")
    resolved = Path(text).resolve()
    for root, prefix in _roots():
        try:
            return prefix + resolved.relative_to(root.resolve()).as_posix()
        except ValueError:
            continue
    return f"{OUTSIDE}/{resolved.name}"


def local_path(recorded: str | None) -> Path | None:
    """The file a portable path names on this machine, where it can tell: a path
    relative to the repository (or an older record's absolute path that still
    exists); None for ``<outside the repository>/...``."""
    if not recorded or recorded.startswith(OUTSIDE):
        return None
    path = Path(recorded)
    if path.is_absolute():
        return path if path.exists() else None
    for root, prefix in _roots():
        if recorded.startswith(prefix) and (root / recorded[len(prefix):]).exists():
            return root / recorded[len(prefix):]
    return path if path.exists() else None


def recorded_data_dir(config: dict, given: Path | None = None, seen_at: str | None = None):
    """The data directory of a recorded run: ``given`` (``--data-dir``), else the
    first of where this machine ran it (``seen_at``), the run's own portable path
    and ``$MAPGPT_DATA`` (else the demo) that holds the run's data: each is checked
    against the digests of the split files the run recorded, so another
    directory's data is never scored as the run's."""
    from .data.datasets import DataDir, default_data_dir

    if given is not None:
        return _checked(DataDir(given), config)
    tried = []
    for candidate in (seen_at and Path(seen_at), local_path(config.get("data_dir")), default_data_dir()):
        if candidate and candidate.is_dir() and candidate not in tried:
            tried.append(candidate)
            try:
                return _checked(DataDir(candidate), config)
            except DataError:
                continue
    raise DataError(f"none of {', '.join(map(str, tried)) or 'the known places'} holds this run's data (recorded as "
                    f"{config.get('data_dir')}): pass --data-dir, or set $MAPGPT_DATA")


def _checked(data, config: dict):
    from .identity import file_digest

    for name, digest in (config.get("data_files") or {}).items():
        path = data.root / name
        if not path.is_file() or file_digest(path) != digest:
            raise DataError(f"{data.root} is not this run's data: its {name} is missing or other than the run's")
    return data
