"""Episodes in flight: the same demo episodes one at a time and with --parallel 2, 4, 8.

    python eval/bench_parallel.py [--episodes 8] [--levels 1,2,4,8] [--backend llama-cpp]
                                  [--base-url URL --server-dialect D]   (with --backend openai)

For each level it prints episodes per hour, seconds per step, generated tokens per
second over the run's wall time, and the floor: the run's uncached prompt tokens
plus its generated tokens, over the prompt-evaluation rate measured in the same
run (llama.cpp in-process), as seconds per step, and the share of the wall time
spent inside ``llama_decode`` (each holds one sequence's tokens: episodes in
flight take turns at the one context). It reports whether every level
gave the same answers as the sequential run (and in how many episodes not), and
ends with one JSON line per level. Further flags go to ``mapgpt-local run``, for
example ``--backend openai --base-url http://127.0.0.1:8080/v1`` for a server.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapgpt_local.cli import build_parser  # noqa: E402
from mapgpt_local.data import DataDir, demo_data_dir  # noqa: E402
from mapgpt_local.data.sampling import select_episodes  # noqa: E402
from mapgpt_local.factory import build_agents  # noqa: E402
from mapgpt_local.runner import run  # noqa: E402


def answers(run_dir: Path) -> dict:
    return {p.name: [s["raw"] for s in json.loads(p.read_text())["steps"]] for p in (run_dir / "episodes").glob("*.json")}


def prompt_rate(agent) -> float | None:
    """Prompt tokens per second of the agent's in-process llama.cpp backend, fresh."""
    backend = agent.backend
    if backend.name != "llama-cpp":
        return None
    from tests.helpers import varied_requests  # noqa: E402
    import dataclasses

    rates = []
    for request in varied_requests(DataDir(demo_data_dir()), 3):
        backend.reset_cache()
        c = backend.complete(dataclasses.replace(request, max_tokens=1, constraint=None))
        rates.append(c.tokens_in / c.prefill_seconds)
    backend.reset_cache()
    return sorted(rates)[len(rates) // 2]


def llama_context(agent):
    """The in-process llama.cpp context of the agent's backend, or None."""
    return getattr(getattr(getattr(agent, "backend", None), "sequence", None), "context", None)


def decode_seconds(agent) -> float | None:
    return getattr(llama_context(agent), "decode_seconds", None)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--levels", default="1,2,4,8")
    parser.add_argument("--thought-chars", type=int, default=300)
    parser.add_argument("--planning-chars", type=int, default=200)
    known, rest = parser.parse_known_args()
    data = DataDir(demo_data_dir())
    results, reference = [], None
    rate = None
    for level in [int(x) for x in known.levels.split(",")]:
        args = build_parser().parse_args(["run", "--limit", str(known.episodes), "--parallel", str(level), "--quiet",
                                          "--thought-chars", str(known.thought_chars),
                                          "--planning-chars", str(known.planning_chars), *rest])
        episodes = select_episodes(data, "demo", "demo", limit=args.limit)
        agents, summarize = build_agents(args, data)
        if rate is None:
            rate = prompt_rate(agents[0])
        decoded_before = decode_seconds(agents[0])
        with tempfile.TemporaryDirectory() as tmp:
            started = time.perf_counter()
            metrics = run(data, episodes, agents, Path(tmp), config={"bench": level}, progress=False,
                          summarize=summarize)
            wall = time.perf_counter() - started
            got = answers(Path(tmp))
        reference = reference or got
        steps = metrics["llm_calls"]
        uncached = steps * metrics["tokens_in_per_step"] * (1 - metrics["cached_prompt_share"])
        generated = steps * metrics["tokens_out_per_step"]
        row = {
            "parallel": level,
            "episodes_per_hour": round(3600 * len(episodes) / wall, 1),
            "seconds_per_step": round(wall / steps, 3),
            "generated_tps": round(generated / wall, 2),
            "floor_seconds_per_step": round((uncached + generated) / rate / steps, 3) if rate else None,
            "prompt_tps": round(rate, 1) if rate else None,
            "cached_prompt_share": round(metrics["cached_prompt_share"], 3),
            "decode_share": (round((decode_seconds(agents[0]) - decoded_before) / wall, 3)
                             if decoded_before is not None else None),
            "same_answers_as_sequential": got == reference,
            "differing_episodes": sum(got.get(k) != v for k, v in reference.items()),
        }
        row["speedup"] = round(row["episodes_per_hour"] / results[0]["episodes_per_hour"], 2) if results else 1.0
        results.append(row)
        print("  ".join(f"{k} {v}" for k, v in row.items()), flush=True)
        del agents
    for row in results:
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
