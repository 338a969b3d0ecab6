"""The paper's Table 4 ablation grid with a local model, beside the paper's figures.

    python eval/paper_tables.py [--data-dir DIR] [--tasks r2r,reverie] [--limit N]
                                [--output eval/results/paper_tables.md] [--runs-dir DIR] [-- RUN FLAGS]

Samples (seeded, fixed): R2R the paper's 72-scene design with one instruction per
scene (``--split train,val_unseen --per-scene 1``: train's 61 scans plus
val-unseen's 11), REVERIE val-unseen 72 (``--sample 72``). On each: no map and no
planning / topological map / map and adaptive planning / coordinates / global
actions with the default model (or what the flags after ``--`` say), and the random,
rule and oracle baselines. Writes the runs side by side with 95% bootstrap
intervals and paired differences (``mapgpt-local report``), the paper's figures
from ``../shared/METHOD.md`` beside them, and the command, model, sample, machine
and date. Runs are kept in ``--runs-dir`` and resumed when the script is rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapgpt_local.provenance import code_version, describe  # noqa: E402
from mapgpt_local.report import build_report, render_markdown  # noqa: E402

SAMPLES = {
    "r2r": ["--dataset", "r2r", "--split", "train,val_unseen", "--per-scene", "1", "--seed", "0"],
    "reverie": ["--dataset", "reverie", "--split", "val_unseen", "--sample", "72", "--seed", "0"],
}
GRID = [
    ("no map, no planning", ["--no-map", "--no-planning"]),
    ("topological map", ["--no-planning"]),
    ("map + adaptive planning", []),
    ("coordinates", ["--map-format", "coordinates"]),
    ("global actions", ["--global-actions"]),
]
BASELINES = [("random", ["--agent", "random"]), ("rule", ["--backend", "rule"]), ("oracle", ["--agent", "oracle"])]
# the paper's figures (GPT-4 / GPT-4V, ../shared/METHOD.md)
PAPER = {
    "r2r": {
        "no map, no planning": "SR 32.9 (GPT-4, 72 scenes)",
        "topological map": "SR 37.5 (GPT-4, 72 scenes)",
        "map + adaptive planning": "NE 5.80, OSR 61.6, SR 41.2, SPL 25.4 (GPT-4, 72 scenes); GPT-4V: 5.62 / 57.9 / 47.7 / 38.1",
        "coordinates": "worse than no map (GPT-4; no figure given)",
        "global actions": "not reported",
    },
    "reverie": {
        "map + adaptive planning": "OSR 42.6, SR 28.4, SPL 14.5 (GPT-4, 500 sampled); GPT-4V: 36.8 / 31.6 / 20.3",
    },
}


def run_name(label: str) -> str:
    return label.replace(", ", "-").replace(" + ", "+").replace(" ", "-")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", type=Path, default=Path(os.environ.get("MAPGPT_DATA", ROOT.parent / "shared" / "vln-data")))
    parser.add_argument("--tasks", default="r2r,reverie")
    parser.add_argument("--limit", type=int, default=None, help="first N episodes of each sample (a quick check)")
    parser.add_argument("--parallel", type=int, default=1)
    parser.add_argument("--only", default=None,
                        help="comma-joined run names to run and tabulate (default: all), e.g. "
                             + ",".join(run_name(label) for label, _ in GRID + BASELINES))
    parser.add_argument("--note", default=None, help="a line for the head of the file (how the runs were made)")
    parser.add_argument("--output", type=Path, default=ROOT / "eval" / "results" / "paper_tables.md")
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "paper_tables")
    parser.add_argument("extra", nargs="*", help="run flags after --, e.g. -- --model M.gguf")
    args = parser.parse_args()
    only = set(args.only.split(",")) if args.only else None
    unknown = (only or set()) - {run_name(label) for label, _ in GRID + BASELINES}
    if unknown:
        parser.error(f"--only: unknown run names {', '.join(sorted(unknown))}")
    started = time.time()
    sections, run_seconds = [], 0.0
    for task in args.tasks.split(","):
        dirs, labels = [], {}
        chosen = [(label, flags) for label, flags in GRID + BASELINES if args.only is None or run_name(label) in only]
        for label, flags in chosen:
            run_dir = args.runs_dir / task / run_name(label)
            command = [sys.executable, "-m", "mapgpt_local", "run", "--data-dir", str(args.data_dir), *SAMPLES[task],
                       "--quiet", "--parallel", str(args.parallel), *flags, *args.extra,
                       *(["--limit", str(args.limit)] if args.limit else []), "--output", str(run_dir)]
            print(f"{task}: {label}", flush=True)
            done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
            if done.returncode != 0:
                print(done.stderr[-3000:], file=sys.stderr)
                return done.returncode
            dirs.append(run_dir)
            labels[run_dir.name] = label
            metrics = json.loads((run_dir / "metrics.json").read_text())
            run_seconds += metrics.get("llm_calls", 0) * metrics.get("seconds_per_step", 0.0)
        report = build_report(dirs, labels=[labels[d.name] for d in dirs], samples=2000, seed=0)
        mapgpt_runs = [d for d in dirs if labels[d.name] in dict(GRID)]
        config = json.loads((mapgpt_runs[-1] / "config.json").read_text()) if mapgpt_runs else {}
        paper = PAPER.get(task, {})
        sections += [f"## {task.upper()}: {' '.join(SAMPLES[task][1:])}" + (f", first {args.limit}" if args.limit else ""),
                     "", render_markdown(report), "Paper (`../shared/METHOD.md`):", ""]
        sections += [f"- {label}: {paper[label]}" for label, _ in GRID if label in paper] or ["- no figures given"]
        missing = [label for label, _ in GRID + BASELINES if label not in labels.values()]
        if missing:
            sections += ["", f"Not run here (`--only`): {'; '.join(missing)}."]
        if config:
            sections += ["", f"Model of the MapGPT rows: {config.get('model_name') or config.get('model_path') or config.get('model') or 'default'} "
                         f"(backend {config.get('backend')}).", ""]
    head = [
        "# The paper's Table 4 grid with a local model",
        "",
        f"- command: `python eval/paper_tables.py {shlex.join(sys.argv[1:])}`",
        f"- machine: {platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}; no GPU",
        f"- written by code {describe(code_version())}; the code column says which code made each row's episodes "
        "(finished runs are reused, so rows may come from earlier code: rerun them into a new --runs-dir to "
        "have one commit)",
        f"- date: {time.strftime('%Y-%m-%d', time.gmtime(started))}; the MapGPT runs took {run_seconds / 60:.0f} min "
        f"(model calls x seconds per call; this invocation {time.time() - started:.0f} s, finished runs are reused)",
        *([f"- note: {args.note}"] if args.note else []),
        "- the baselines: random (seeded walk), rule (word overlap, no LLM), oracle (the annotated path)",
        "",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(head + sections))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
