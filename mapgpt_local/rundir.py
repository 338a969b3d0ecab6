"""A run directory's files, written so that no finished episode can be lost.

- Every whole-file write goes to a temporary file in the same directory that then
  replaces the target (``os.replace``): a kill or a full disk leaves the old file
  or the new one, never half of either.
- ``preds.jsonl`` is only appended to; it is rewritten (atomically) only to drop
  a last line that an interrupted append cut short.
- One process at a time: ``lock()`` holds an exclusive ``flock`` on ``.lock``
  (released by the kernel when the process dies, so a killed run never leaves a
  stale lock); a second process gets an error naming the holder's pid.
- The run's identity (``config.json``) must match on resume, key by key.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import sys
from pathlib import Path

from .errors import MapGPTError

PREDS = "preds.jsonl"
FAILURES = "failures.jsonl"
EPISODES = "episodes"
SUBMISSION = "submission.json"
METRICS = "metrics.json"
CONFIG = "config.json"
# where this machine had the run's data: a hint for the commands that read the run
# back, never part of its identity (which is portable) and not worth committing
LOCAL = "local.json"
LOCK = ".lock"


class RunDirError(MapGPTError):
    """A run directory that cannot be used as asked."""


def atomic_write_text(path: Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise RunDirError(f"could not write {path} ({exc.strerror or exc}); the previous version is intact") from None
        raise


def finite(value):
    """``value`` with every non-finite float replaced by None, so that the JSON is
    strict (``Infinity`` and ``NaN`` are not JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


def dump_json(obj, **kw) -> str:
    return json.dumps(finite(obj), allow_nan=False, **kw)


def atomic_write_json(path: Path, obj, **kw) -> None:
    atomic_write_text(path, dump_json(obj, **kw) + "\n")


# Recorded in config.json but not compared: which code made a run (each finished
# episode records its own in preds.jsonl, so a resume by other code is allowed, said
# in one line, and every row keeps what made it) and which directories `merge` put
# together (a merged run resumes like the single run it stands for, to finish the
# episodes its parts lacked).
PROVENANCE_KEYS = frozenset({"code", "merged_from"})

# Settings that joined the `run` command's identity later, with the value every run
# made before them had: such a run resumes (and compares) as a run with that value.
# Only identities written by `run` (they all name their backend) get them.
LEGACY_SETTINGS = {"weight_layout": "repacked", "forced_tokens": "batch", "objects": "auto", "stop_bias": 0.0}

# Keys an identity holds paths in. Older identities held absolute paths: they read
# back in the portable form (``locations.portable_path``) that identities now hold.
PATH_KEYS = ("data_dir", "model", "model_path", "lora", "lora_path", "captions", "image_root", "prompts",
             "grammars", "script", "mmproj")

# Keys derived from others (the registry name of the model the digest identifies):
# compared only where the older identity has them.
DERIVED_KEYS = frozenset({"model_name"})


def portable_config(config: dict) -> dict:
    from .locations import portable_path

    out = dict(config)
    for key in PATH_KEYS:
        if isinstance(out.get(key), str) and Path(out[key]).is_absolute():
            out[key] = portable_path(out[key])
    if isinstance(out.get("merged_from"), list):  # older merges listed the parts' paths
        out["merged_from"] = [{"path": portable_path(p), "shard": None, "episodes": None} if isinstance(p, str) else p
                              for p in out["merged_from"]]
    return out


def read_config(run_dir: Path, *, required: bool = True) -> dict:
    """A run directory's ``config.json`` (its identity); ``{}`` when absent and not
    ``required``; an error naming the file when unreadable."""
    path = Path(run_dir) / CONFIG
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        if required:
            raise RunDirError(f"{run_dir}: no {CONFIG}; not a run directory") from None
        return {}
    except (OSError, json.JSONDecodeError) as exc:
        raise RunDirError(f"{path} is unreadable ({exc}); it identifies the run") from None
    if not isinstance(config, dict):
        raise RunDirError(f"{path} is not a JSON object")
    return portable_config({**LEGACY_SETTINGS, **config} if "backend" in config else config)


def has_episodes(run_dir: Path) -> bool:
    """Whether ``run_dir`` has finished an episode (a non-empty ``preds.jsonl``)."""
    preds = Path(run_dir) / PREDS
    return preds.is_file() and preds.stat().st_size > 0


def episode_log_path(output: Path, instr_id: str) -> Path:
    return Path(output) / EPISODES / f"{instr_id.replace('/', '_')}.json"


def read_jsonl_rows(path: Path, *, key: str = "instr_id") -> tuple[dict[str, dict], bool]:
    """Rows of a JSONL run file by ``key``, and whether its last line was cut short
    (an interrupted append, dropped with a warning). Any other bad line is an error
    naming the file and line."""
    rows: dict[str, dict] = {}
    if not path.is_file():
        return rows, False
    text = path.read_text()
    lines = text.split("\n")
    cut = False
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # no newline after it: the append was cut short
                print(f"warning: {path}: dropping a truncated last line (an interrupted write)", file=sys.stderr)
                cut = True
                continue
            raise RunDirError(f"{path}: line {i + 1} is not valid JSON") from None
        if not isinstance(row, dict) or not isinstance(row.get(key), str):
            raise RunDirError(f"{path}: line {i + 1} has no {key!r} string")
        if row[key] in rows:
            raise RunDirError(f"{path}: line {i + 1} repeats {key} {row[key]!r} (two processes wrote this run?)")
        rows[row[key]] = row
    # a whole last row without its newline still needs one before the next append
    return rows, cut or (bool(text) and not text.endswith("\n"))


class RunDir:
    """One run's directory."""

    def __init__(self, path: Path):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"--output {self.path} is a file, not a run directory")
        self._lock_fh = None

    def file(self, name: str) -> Path:
        return self.path / name

    @contextlib.contextmanager
    def lock(self):
        """Hold the directory for this process for the duration of the block."""
        self.path.mkdir(parents=True, exist_ok=True)
        fh = open(self.file(LOCK), "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise RunDirError(f"{self.path} is in use by another run (process {holder}); "
                              "wait for it to finish or choose another --output") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._lock_fh = fh
        try:
            yield self
        finally:
            self._lock_fh = None
            fh.close()  # closing releases the flock

    # -- identity ---------------------------------------------------------
    def check_identity(self, config: dict) -> str | None:
        """Write ``config.json`` for a new run; for an existing one, refuse any
        difference but in ``PROVENANCE_KEYS``, naming every key that differs.
        Returns a one-line note when other code resumes the run."""
        path = self.file(CONFIG)
        if not path.exists():
            if has_episodes(self.path):
                raise RunDirError(f"{self.path} holds finished episodes ({PREDS}) but no {CONFIG}, so nothing says "
                                  "which settings made them: use a new --output (or restore its config.json)")
            atomic_write_json(path, config, indent=2, sort_keys=True)
            return None
        try:
            old = read_config(self.path)
        except RunDirError as exc:
            raise RunDirError(f"{exc}, so this directory cannot be resumed: use a new --output") from None
        keys = sorted((set(old) | set(config)) - PROVENANCE_KEYS - (DERIVED_KEYS - set(old)))
        diff = [k for k in keys if old.get(k) != config.get(k)]
        if diff:
            shown = "; ".join(f"{k}: {_short(old.get(k))} -> {_short(config.get(k))}" for k in diff)
            raise RunDirError(f"{self.path} holds a run with other settings ({shown}); use a new --output directory")
        if "code" in config and old.get("code") != config["code"]:
            from .provenance import describe

            return (f"note: {self.path} was started by code {describe(old.get('code'))}; episodes finished now are "
                    f"made by {describe(config['code'])} (each row of {PREDS} records its code)")
        return None

    # -- predictions ------------------------------------------------------
    def finished(self) -> dict[str, dict]:
        """Finished episodes; a cut-short last line is dropped by an atomic rewrite."""
        path = self.file(PREDS)
        rows, cut = read_jsonl_rows(path)
        if cut:
            atomic_write_text(path, "".join(dump_json(r) + "\n" for r in rows.values()))
        return rows

    def append(self, name: str, row: dict) -> None:
        try:
            with open(self.file(name), "a") as fh:
                fh.write(dump_json(row) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise RunDirError(f"could not append to {self.file(name)} ({exc.strerror or exc}); the episodes "
                              "before this one are intact, and a resume drops the cut-short line") from None

    def write_failures(self, failures: dict[str, dict]) -> None:
        """``failures.jsonl`` holds exactly these (removed when there are none)."""
        if failures:
            atomic_write_text(self.file(FAILURES), "".join(dump_json(f) + "\n" for f in failures.values()))
        elif self.file(FAILURES).exists():
            self.file(FAILURES).unlink()

    def write_episode_log(self, row: dict) -> None:
        """Move an agent's bulky per-step record (prompts, raw outputs) out of the preds row."""
        agent = row.get("agent") or {}
        if "steps" not in agent:
            return
        log = {"instr_id": row["instr_id"], "scan": row["scan"], "system": agent.pop("system", ""),
               "steps": agent.pop("steps")}
        path = episode_log_path(self.path, row["instr_id"])
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, log, indent=1)


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def run_data(run_dir: Path, given: Path | None = None):
    """The ``DataDir`` a run was made on (``locations.recorded_data_dir``)."""
    from .locations import recorded_data_dir

    config = read_config(run_dir)
    try:
        seen_at = json.loads((Path(run_dir) / LOCAL).read_text()).get("data_dir")
    except (OSError, ValueError, AttributeError):
        seen_at = None
    return recorded_data_dir(config, given, seen_at)
