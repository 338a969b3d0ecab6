"""Combine the shard directories of one run into a single run directory.

``mapgpt-local run --shard I/K`` runs one part of the selected episodes; every
shard's ``config.json`` is the same identity but for ``shard``. ``merge`` checks
that, puts the finished episodes back in the selection's order and writes the
submission and metrics a single run would have written.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from .locations import portable_path
from .errors import MapGPTError
from .rundir import (CONFIG, FAILURES, LOCAL, METRICS, PREDS, PROVENANCE_KEYS, RunDir, atomic_write_json, atomic_write_text,
                     dump_json, episode_log_path, read_config, read_jsonl_rows, run_data)

SHARD_KEY = "shard"


def merge_runs(run_dirs: list[Path], output: Path) -> dict:
    """Merge ``run_dirs`` (shards of one run, or resumable parts of it) into ``output``;
    returns the merged metrics. Refuses mixed settings, naming the keys that differ,
    and an episode finished in two of them."""
    from .data.sampling import select_episodes
    from .runlog import EpisodeRow, summarize_rows
    from .runner import write_outputs

    if not run_dirs:
        raise MapGPTError("merge needs at least one run directory")
    configs = [read_config(Path(d)) for d in run_dirs]
    ignored = {SHARD_KEY} | PROVENANCE_KEYS  # each row records the code that made it
    base = {k: v for k, v in configs[0].items() if k not in ignored}
    for d, config in zip(run_dirs[1:], configs[1:]):
        other = {k: v for k, v in config.items() if k not in ignored}
        diff = sorted(k for k in set(base) | set(other) if base.get(k) != other.get(k))
        if diff:
            raise MapGPTError(f"{d} was run with other settings than {run_dirs[0]} ({', '.join(diff)}): "
                              "only shards of one run can be merged")
    shards = {tuple(c[SHARD_KEY]) if c.get(SHARD_KEY) else None for c in configs}
    counts = {s[1] for s in shards if s}
    if len(counts) > 1:
        raise MapGPTError(f"the directories split the run into different numbers of shards ({sorted(counts)})")

    data = run_data(run_dirs[0])
    episodes = select_episodes(data, base["dataset"], base["split"], sample=base.get("sample"),
                               per_scene=base.get("per_scene"), seed=base.get("seed", 0), limit=base.get("limit"),
                               scans=base.get("scans"))
    rows: dict[str, dict] = {}
    failures: dict[str, dict] = {}
    source: dict[str, Path] = {}
    for d in map(Path, run_dirs):
        finished, _ = read_jsonl_rows(d / PREDS)
        for instr_id, row in finished.items():
            EpisodeRow.from_json(row, str(d / PREDS))  # a malformed row is named here, not copied
            if instr_id in rows:
                raise MapGPTError(f"episode {instr_id} is finished in both {source[instr_id]} and {d}")
            rows[instr_id], source[instr_id] = row, d
        failed, _ = read_jsonl_rows(d / FAILURES)
        failures.update(failed)
    known = {ep.id for ep in episodes}
    stray = sorted(set(rows) - known)
    if stray:
        raise MapGPTError(f"{source[stray[0]]} holds episode {stray[0]}, which this run's selection does not include")

    out = RunDir(output)
    with out.lock():
        if out.file(PREDS).exists():
            raise MapGPTError(f"{output} already holds a run; merge into a new directory")
        merged_config = {**base, "merged_from": [_part(Path(d), c) for d, c in zip(run_dirs, configs)]}
        atomic_write_json(out.file(CONFIG), merged_config, indent=2, sort_keys=True)
        atomic_write_json(out.file(LOCAL), {"data_dir": str(data.root.resolve())})
        ordered = [rows[ep.id] for ep in episodes if ep.id in rows]
        atomic_write_text(out.file(PREDS), "".join(dump_json(r) + "\n" for r in ordered))
        for row in ordered:
            log = episode_log_path(source[row["instr_id"]], row["instr_id"])
            if log.is_file():
                target = episode_log_path(output, row["instr_id"])
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(log, target)
        remaining = {k: v for k, v in failures.items() if k not in rows}
        out.write_failures(remaining)
        extra = summarize_rows(ordered) if base.get("agent") == "mapgpt" else {}
        extra.update(failed=len(remaining), wall_seconds=round(sum(_wall(Path(d)) for d in run_dirs), 3),
                     missing=len(episodes) - len(ordered))
        if shards != {None}:
            k = next(iter(counts))
            present = sorted(s[0] for s in shards if s)
            extra["shards"] = {"of": k, "present": present, "missing": [i for i in range(1, k + 1) if i not in present]}
        return write_outputs(out, episodes, rows, extra)


def _part(run_dir: Path, config: dict) -> dict:
    """What a merged run records of one of its parts (provenance, never compared)."""
    shard = config.get(SHARD_KEY)
    return {"path": portable_path(run_dir), "shard": f"{shard[0]}/{shard[1]}" if shard else None,
            "episodes": len(read_jsonl_rows(run_dir / PREDS)[0])}


def _wall(run_dir: Path) -> float:
    try:
        return float(json.loads((run_dir / METRICS).read_text()).get("wall_seconds") or 0.0)
    except (OSError, ValueError, AttributeError):
        return 0.0

