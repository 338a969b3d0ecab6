"""Seconds per step of the main job when other processes share the cores.

    python eval/bench_shared_cores.py [--limit 1] [--hogs 2] [-- RUN FLAGS]

Runs the first ``--limit`` demo episodes (``--options-layout lines``, short answers)
alone, then beside ``--hogs`` busy processes with the default threads and with
``--threads 1``, and prints seconds per model call for each, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOG = "while True: pass"


def seconds_per_step(out: Path, extra: list[str], limit: int) -> float:
    command = [sys.executable, "-m", "mapgpt_local", "run", "--limit", str(limit), "--options-layout", "lines",
               "--quiet", "--output", str(out), *extra]
    subprocess.run(command, cwd=ROOT, check=True, capture_output=True)
    return json.loads((out / "metrics.json").read_text())["seconds_per_step"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, default=1)
    parser.add_argument("--hogs", type=int, default=2)
    parser.add_argument("extra", nargs="*", help="further run flags after --, e.g. -- --max-actions 2")
    args = parser.parse_args()
    figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        figures["alone"] = seconds_per_step(Path(tmp) / "alone", args.extra, args.limit)
        hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
        try:
            figures["shared, default threads"] = seconds_per_step(Path(tmp) / "shared", args.extra, args.limit)
            figures["shared, --threads 1"] = seconds_per_step(Path(tmp) / "one", [*args.extra, "--threads", "1"],
                                                             args.limit)
        finally:
            for hog in hogs:
                hog.kill()
    for name, value in figures.items():
        print(f"{name:<26} {value:.2f} s per step")
    print(json.dumps({"benchmark": "shared_cores", "hogs": args.hogs, **figures}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
