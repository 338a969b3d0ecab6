"""Simulator + scoring benchmark: the oracle over all of R2R val-unseen.

    python eval/bench_sim.py [--data-dir ../shared/vln-data]

Prints wall time (load, run, score) and peak resident memory, then one JSON line.
Target on the 2-core reference machine: under 10 s and under 1 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapgpt_local.agents import OracleAgent  # noqa: E402
from mapgpt_local.data import DataDir, load_episodes  # noqa: E402
from mapgpt_local.metrics import aggregate  # noqa: E402
from mapgpt_local.runner import run_episode  # noqa: E402
from mapgpt_local.sim import NavEnv  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = os.environ.get("MAPGPT_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "vln-data"))
    parser.add_argument("--data-dir", default=default)
    args = parser.parse_args()

    started = time.perf_counter()
    data = DataDir(Path(args.data_dir))
    episodes = load_episodes(data, "r2r", "val_unseen")
    loaded = time.perf_counter()
    env = NavEnv(data.graphs)
    scores = [run_episode(env, OracleAgent(), ep).scores for ep in episodes]
    metrics = aggregate(scores)
    done = time.perf_counter()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"episodes            {len(episodes)}")
    print(f"load (s)            {loaded - started:.2f}")
    print(f"run + score (s)     {done - loaded:.2f}")
    print(f"wall (s)            {done - started:.2f}   (target < 10)")
    print(f"peak memory (MB)    {peak_mb:.0f}   (target < 1024)")
    print(f"oracle SR / SPL     {metrics['sr']:.2f} / {metrics['spl']:.2f}")
    print(json.dumps({"benchmark": "sim", "episodes": len(episodes), "wall_s": round(done - started, 3),
                      "peak_mb": round(peak_mb, 1), "sr": metrics["sr"], "spl": round(metrics["spl"], 4)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
