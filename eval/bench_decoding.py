"""Decoding benchmark for the local backends on the demo environment.

    python eval/bench_decoding.py [--backend llama-cpp|transformers|all] [--model M] [--prompts N]

For each available backend it prints prompt tokens/s (fresh, nothing cached),
generation tokens/s unconstrained and constrained (llguidance; for llama.cpp also
its own GBNF sampler; transformers: outlines-core, after the one-off index build
reported as grammar_compile_s), the constrained/unconstrained ratio, the share of prompt
tokens served from the KV cache, and seconds per agent step and per episode of a MapGPT run on the demo episodes. Ends with one JSON line per backend holding at
least ``backend, model, prompt_tps, unconstrained_tps, constrained_tps``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapgpt_local.data import DataDir, demo_data_dir, load_episodes  # noqa: E402
from mapgpt_local.errors import MapGPTError  # noqa: E402
from mapgpt_local.llm.registry import ModelRegistry  # noqa: E402
from mapgpt_local.mapgpt import MapGPTAgent, MapGPTConfig, PromptTemplates  # noqa: E402
from mapgpt_local.mapgpt.record import summarize_runs  # noqa: E402
from mapgpt_local.observe import Observer  # noqa: E402
from mapgpt_local.runner import run_episode  # noqa: E402
from mapgpt_local.sim import NavEnv  # noqa: E402
from tests.helpers import varied_requests  # noqa: E402


def generation_tps(backend, requests) -> float:
    """Generated tokens per second of decoding time (prompt evaluation excluded)."""
    tokens = seconds = 0.0
    for r in requests:
        c = backend.complete(r)
        if c.tokens_out > 1:
            tokens += c.tokens_out
            seconds += c.seconds - c.prefill_seconds
    return tokens / seconds if seconds else 0.0


def prompt_tps(backend, requests) -> float:
    rates = []
    for r in requests:
        reset_cache(backend)
        c = backend.complete(dataclasses.replace(r, max_tokens=1, constraint=None))
        rates.append(c.tokens_in / c.prefill_seconds)
    return statistics.median(rates)


def reset_cache(backend) -> None:
    backend.reset_cache()


def compile_seconds(backend, requests) -> float:
    """Mean seconds to build each distinct constraint's token matcher once (llguidance
    computes its masks lazily; outlines-core builds its index here, then keeps it for
    the rest of a run, so the generation figures below are measured with it built)."""
    distinct = {r.constraint: r for r in requests}
    started = time.perf_counter()
    for constraint in distinct:
        backend.engine.matcher(constraint)
    return (time.perf_counter() - started) / len(distinct)


def agent_figures(backend, data, episodes: int, thought: int, planning: int) -> dict:
    agent = MapGPTAgent(backend, Observer.from_data(data), PromptTemplates.load(),
                        MapGPTConfig(thought_chars=thought, planning_chars=planning))
    env = NavEnv(data.graphs)
    rows, started = [], time.perf_counter()
    for ep in load_episodes(data, "demo", "demo")[:episodes]:
        run_episode(env, agent, ep)
        rows.append(agent.episode_record().figures)
    wall = time.perf_counter() - started
    figures = summarize_runs(rows)
    figures["seconds_per_episode"] = wall / len(rows)
    return figures


def bench(backend, label: str, args, data) -> dict:
    requests = varied_requests(data, args.prompts)
    bounded = [dataclasses.replace(r, temperature=0.0, constraint=dataclasses.replace(
        r.constraint, thought_chars=args.thought_chars, planning_chars=args.planning_chars)) for r in requests]
    free = [dataclasses.replace(r, constraint=None, max_tokens=args.free_tokens) for r in bounded]
    result = {"backend": backend.name, "model": label}
    result["prompt_tps"] = prompt_tps(backend, requests[:3])
    result["grammar_compile_s"] = compile_seconds(backend, bounded)
    result["unconstrained_tps"] = generation_tps(backend, free)
    result["constrained_tps"] = generation_tps(backend, bounded)
    if backend.name == "llama-cpp":
        gbnf = dataclasses.replace(backend, engine=dataclasses.replace(backend.engine, grammar_engine="gbnf"))
        result["constrained_gbnf_tps"] = generation_tps(gbnf, bounded[: max(2, len(bounded) // 2)])
    result["constrained_ratio"] = result["constrained_tps"] / result["unconstrained_tps"] if result["unconstrained_tps"] else 0.0
    result.update(agent_figures(backend, data, args.episodes, args.thought_chars, args.planning_chars))
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in result.items()}


def load_backend(name: str, model: str | None):
    spec = ModelRegistry.load().resolve(model, name)
    if name == "llama-cpp":
        from mapgpt_local.llm import llama_cpp

        return llama_cpp.load(spec), spec.name
    from mapgpt_local.llm import hf

    return hf.load(spec), spec.name


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default="llama-cpp", choices=["llama-cpp", "transformers", "all"])
    parser.add_argument("--model", default=None, help="registry name or path (default: the backend's default)")
    parser.add_argument("--prompts", type=int, default=6, help="prompts per figure")
    parser.add_argument("--episodes", type=int, default=3, help="demo episodes for the agent figures")
    parser.add_argument("--thought-chars", type=int, default=300)
    parser.add_argument("--planning-chars", type=int, default=300)
    parser.add_argument("--free-tokens", type=int, default=160, help="token limit of unconstrained answers")
    args = parser.parse_args()

    data = DataDir(demo_data_dir())
    names = ["llama-cpp", "transformers"] if args.backend == "all" else [args.backend]
    lines = []
    for name in names:
        try:
            backend, label = load_backend(name, args.model)
        except (MapGPTError, ImportError) as exc:
            print(f"{name}: not available here ({exc})")
            continue
        result = bench(backend, label, args, data)
        for key, value in result.items():
            print(f"{name:<13} {key:<22} {value}")
        lines.append(result)
    for result in lines:
        print(json.dumps(result))
    return 0 if lines else 1


if __name__ == "__main__":
    sys.exit(main())
