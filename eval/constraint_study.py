"""A constrained-decoding study: the same episodes under every decoding setting.

    python eval/constraint_study.py [--episodes 10] [--dataset demo] [--temperatures 0,0.7,1.5]
                                    [--output eval/results/constraint_study.md] [--runs-dir DIR]

Settings: with the grammar (llguidance and llama.cpp's GBNF engine) and without
(``--no-grammar``), text and JSON answers, each temperature. Every run records the
option letters' probabilities at ``Action:`` (``--action-scores``), from which the
action's entropy (bits, mean over steps) comes. Writes a Markdown table of parse
failure rate, SR, tokens in/out and seconds per step and entropy, with the command,
model, sample, machine and date that produced it. The run directories are kept
(``--runs-dir``), so the table can be rebuilt and the runs re-reported.
"""

from __future__ import annotations

import argparse
import json
import math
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
from mapgpt_local.locations import portable_path  # noqa: E402


def settings(temperatures: list[float]) -> list[tuple[str, list[str]]]:
    out = []
    for response_format in ("text", "json"):
        for engine in ("llguidance", "gbnf", None):
            for t in temperatures:
                name = f"{response_format}, {'no grammar' if engine is None else engine}, T={t:g}"
                flags = ["--response-format", response_format, "--temperature", str(t)]
                flags += ["--no-grammar"] if engine is None else ["--grammar-engine", engine]
                out.append((name, flags))
    return out


def entropy_bits(run_dir: Path) -> float | None:
    values = []
    for log in (run_dir / "episodes").glob("*.json"):
        for step in json.loads(log.read_text())["steps"]:
            scores = step.get("option_scores")
            if scores and len(scores) > 1:
                values.append(-sum(p * math.log2(p) for p in scores.values() if p > 0))
    return sum(values) / len(values) if values else None


def rows_code(run_dir: Path) -> str:
    """The code that made a run's finished episodes (each row records its own)."""
    from mapgpt_local.report import code_of
    from mapgpt_local.runlog import EpisodeRow

    config = json.loads((run_dir / "config.json").read_text())
    preds = run_dir / "preds.jsonl"
    rows = [EpisodeRow.from_json(json.loads(line), str(preds)) for line in preds.read_text().splitlines() if line.strip()]
    return code_of(rows, config)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--dataset", default="demo")
    parser.add_argument("--split", default=None)
    parser.add_argument("--temperatures", default="0,0.7,1.5")
    parser.add_argument("--max-tokens", type=int, default=200, help="limit of unconstrained answers")
    parser.add_argument("--thought-chars", type=int, default=300)
    parser.add_argument("--planning-chars", type=int, default=200)
    parser.add_argument("--output", type=Path, default=ROOT / "eval" / "results" / "constraint_study.md")
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "constraint_study")
    parser.add_argument("extra", nargs="*", help="further run flags after --, e.g. -- --model M.gguf")
    args = parser.parse_args()
    temperatures = [float(t) for t in args.temperatures.split(",")]
    base = ["run", "--dataset", args.dataset, "--limit", str(args.episodes), "--quiet", "--action-scores",
            "--max-tokens", str(args.max_tokens), "--thought-chars", str(args.thought_chars),
            "--planning-chars", str(args.planning_chars), *(["--split", args.split] if args.split else []),
            *args.extra]
    rows = []
    started = time.time()
    for name, flags in settings(temperatures):
        run_dir = args.runs_dir / name.replace(", ", "_").replace(" ", "-").replace("=", "")
        command = [sys.executable, "-m", "mapgpt_local", *base, *flags, "--output", str(run_dir)]
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
        if done.returncode != 0:
            print(done.stderr[-2000:], file=sys.stderr)
            return done.returncode
        m = json.loads((run_dir / "metrics.json").read_text())
        rows.append({"setting": name, "n": m["n"], "parse_failure_rate": m["parse_failure_rate"], "sr": m["sr"],
                     "spl": m["spl"], "tokens_in_per_step": m["tokens_in_per_step"],
                     "tokens_out_per_step": m["tokens_out_per_step"], "seconds_per_step": m["seconds_per_step"],
                     "entropy_bits": entropy_bits(run_dir), "code": rows_code(run_dir),
                     "run_dir": portable_path(run_dir)})
        print(json.dumps(rows[-1]), flush=True)
    first_run = args.runs_dir / settings(temperatures)[0][0].replace(", ", "_").replace(" ", "-").replace("=", "")
    config = json.loads((first_run / "config.json").read_text())
    lines = [
        "# Constrained-decoding study",
        "",
        f"- command: `python eval/constraint_study.py {shlex.join(sys.argv[1:])}` "
        f"(each setting: `mapgpt-local {shlex.join(base)} <setting flags>`)",
        f"- model: {config.get('model_name') or config.get('model_path') or config.get('model') or 'default'} (backend {config.get('backend')})",
        f"- sample: the first {args.episodes} episodes of {args.dataset} {config.get('split')}",
        f"- machine: {platform.machine()}, {os.cpu_count()} CPU cores, {platform.python_implementation()} "
        f"{platform.python_version()}; no GPU",
        f"- date: {time.strftime('%Y-%m-%d', time.gmtime(started))}; {time.time() - started:.0f} s in all",
        f"- written by code {describe(code_version())}; the code column says which code made each row's episodes "
        "(a run resumed from an earlier invocation keeps its rows)",
        "",
        "| setting | n | parse failures (per call) | SR | SPL | tokens in/step | tokens out/step | s/step | action entropy (bits) | code |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        entropy = "-" if r["entropy_bits"] is None else f"{r['entropy_bits']:.2f}"
        lines.append(f"| {r['setting']} | {r['n']} | {100 * r['parse_failure_rate']:.1f}% | {r['sr']:.1f} | "
                     f"{r['spl']:.1f} | {r['tokens_in_per_step']:.0f} | {r['tokens_out_per_step']:.1f} | "
                     f"{r['seconds_per_step']:.2f} | {entropy} | {r['code']} |")
    lines += ["", "Unparseable answers (only without the grammar) take the reference's fallback: the first "
              "movement option before step 3, stop after. Entropy is of the option letters' probabilities at "
              "`Action:` (with the grammar, over the current options only).", ""]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
