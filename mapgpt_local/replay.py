"""Reprint a finished MapGPT episode step by step from its run directory."""

from __future__ import annotations

import json
import math
from pathlib import Path

from .errors import MapGPTError
from .mapgpt.record import StepRecord
from .rundir import PREDS, episode_log_path, read_jsonl_rows


def replay(run_dir: Path, instr_id: str | None = None, *, full: bool = False, out=None) -> int:
    import sys

    out = out or sys.stdout
    if not Path(run_dir).is_dir():
        raise MapGPTError(f"{run_dir} is not a run directory")
    rows, _ = read_jsonl_rows(Path(run_dir) / PREDS)
    if not rows:
        raise MapGPTError(f"{run_dir}: no finished episodes ({PREDS} missing or empty)")
    instr_id = instr_id or next(iter(rows))
    if instr_id not in rows:
        raise MapGPTError(f"{run_dir}: no episode {instr_id!r}; finished: {', '.join(list(rows)[:10])}")
    path = episode_log_path(run_dir, instr_id)
    if not path.is_file():
        raise MapGPTError(f"{path} does not exist: the agent of this run keeps no per-step log (only MapGPT does)")
    try:
        log = json.loads(path.read_text())
        steps = [StepRecord.from_json(s) for s in log["steps"]]
        scan, system = log["scan"], log.get("system", "")
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise MapGPTError(f"{path}: not a readable episode log ({exc})") from None
    row = rows[instr_id]
    print(f"episode {instr_id} (scan {scan}), {len(steps)} decisions", file=out)
    if full:
        print("--- system ---\n" + system, file=out)
    for s in steps:
        print(f"\n=== step {s.step} at {s.viewpoint} (heading {math.degrees(s.heading):.0f} deg) ===", file=out)
        head, sep, options = s.prompt.partition("Action options")
        print(s.prompt if full or not sep else sep + options, file=out)
        print(f"--- answer ({s.tokens_in} in / {s.tokens_out} out, {s.seconds:.2f} s) ---\n{s.raw}", file=out)
        if s.parse_error:
            print(f"!!! parse failure: {s.parse_error}", file=out)
        if s.fallback:
            print(f"!!! fallback: {s.fallback}", file=out)
        if s.shrunk:
            print(f"(shrunk: {'; '.join(s.shrunk)})", file=out)
        a = s.action
        print(f">>> {a['label']}: {a['text']}" + (f" (route {' -> '.join(s.route)})" if s.route else ""), file=out)
    scores = row["scores"]
    print(f"\nresult: sr {scores['sr']:.0f}, ne {scores['ne']:.2f} m, spl {scores['spl']:.2f}, steps {scores['steps']}", file=out)
    return 0
