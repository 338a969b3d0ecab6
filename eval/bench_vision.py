"""Constraint cost on the llama.cpp multimodal path (the vision chat handler's sampling loop).

    python eval/bench_vision.py [--model GGUF --mmproj GGUF --chat-format llava-1-5] [--prompts N]

Without a model it builds a stand-in: the tiny random LLaVA pair of
tests/tiny_gguf.py with Gemma 3's 262k-token vocabulary (read from the default
model's GGUF), so the constraint costs what it costs on a real vocabulary while
the model itself costs next to nothing: the figures are the constraint's own
milliseconds per token, to add to a real model's. For each engine (none,
llguidance, llama.cpp's GBNF sampler) it prints generation tokens/s and ms per
token, the prompt (images included) excluded, the share of prompt positions
served from the KV cache, and ends with one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapgpt_local.data import DataDir, demo_data_dir  # noqa: E402
from mapgpt_local.llm import llama_cpp  # noqa: E402
from mapgpt_local.llm.registry import ModelRegistry, ModelSpec  # noqa: E402
from eval.bench_decoding import generation_tps  # noqa: E402
from tests.helpers import varied_requests  # noqa: E402


def stand_in(folder: Path) -> tuple[Path, Path]:
    from tests.tiny_gguf import build_llava_pair, vocabulary_of

    gemma = ModelRegistry.load().resolve(None, "llama-cpp").locate()
    print(f"building a tiny LLaVA stand-in with the vocabulary of {gemma.name} ...", file=sys.stderr)
    return build_llava_pair(folder, vocab=vocabulary_of(gemma))


def generation_rate(backend, requests) -> tuple[float, float]:
    """Tokens/s and ms/token of generation, the prompt's evaluation excluded."""
    tps = generation_tps(backend, requests)
    return tps, 1000 / tps


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="multimodal GGUF (default: the stand-in)")
    parser.add_argument("--mmproj", type=Path, default=None, help="its projector GGUF")
    parser.add_argument("--chat-format", default="llava-1-5")
    parser.add_argument("--prompts", type=int, default=6)
    parser.add_argument("--n-ctx", type=int, default=8192)
    args = parser.parse_args()
    if (args.model is None) != (args.mmproj is None):
        parser.error("give both --model and --mmproj, or neither (the stand-in)")

    with tempfile.TemporaryDirectory() as tmp:
        model, projector = (args.model, args.mmproj) if args.model else stand_in(Path(tmp))
        spec = ModelSpec(model.stem, "llama-cpp", {"path": str(model)}, chat_format=args.chat_format, images=True)
        backend = llama_cpp.load(spec, n_ctx=args.n_ctx, mmproj=projector)
        requests = [dataclasses.replace(r, temperature=1.0, seed=i, constraint=dataclasses.replace(
                        r.constraint, thought_chars=120, planning_chars=80, distance_chars=20))
                    for i, r in enumerate(varied_requests(DataDir(demo_data_dir()), args.prompts, one_stage=True))]
        prompts = [backend.complete(dataclasses.replace(r, constraint=None, max_tokens=1)) for r in requests]
        budget = max(r.constraint.token_budget(r.max_tokens) for r in requests)
        free = [dataclasses.replace(r, constraint=None, max_tokens=budget // 2) for r in requests]
        result = {"model": spec.name, "prompt_seconds": statistics.median(c.prefill_seconds for c in prompts),
                  "cached_prompt_share": sum(c.cached_tokens for c in prompts) / sum(c.tokens_in for c in prompts)}
        result["unconstrained_tps"], result["unconstrained_ms"] = generation_rate(backend, free)
        for engine in ("llguidance", "gbnf"):
            tps, ms = generation_rate(dataclasses.replace(backend, engine=dataclasses.replace(backend.engine, grammar_engine=engine)), requests)
            result[f"{engine}_tps"], result[f"{engine}_ms"] = tps, ms
        for engine in ("llguidance", "gbnf"):
            result[f"{engine}_overhead_ms"] = result[f"{engine}_ms"] - result["unconstrained_ms"]
    result = {k: round(v, 3) if isinstance(v, float) else v for k, v in result.items()}
    for key, value in result.items():
        print(f"{key:<24} {value}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
