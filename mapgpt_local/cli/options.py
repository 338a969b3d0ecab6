"""The options several commands share, and the argparse types that check them."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def bounded(kind, low=None, high=None):
    """An argparse type: ``kind`` (int or float) within [low, high], one clear line otherwise."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if low is not None and value < low:
            raise argparse.ArgumentTypeError(f"{value} is below the smallest allowed, {low}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"{value} is above the largest allowed, {high}")
        return value
    parse.__name__ = kind.__name__
    return parse


def shard_spec(text: str) -> tuple[int, int]:
    """``I/K``: the I-th (1-based) of K shards."""
    try:
        index, shards = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not I/K (for example 2/4)") from None
    if shards < 1 or not 1 <= index <= shards:
        raise argparse.ArgumentTypeError(f"{text!r}: need 1 <= I <= K")
    return index, shards


POSITIVE = bounded(int, 1)
SEED = bounded(int, 0, 2**31 - 1)  # llama.cpp reads a negative seed as "random"


def add_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default="demo", choices=["demo", "r2r", "reverie"])
    p.add_argument("--split", default=None, help="split(s), comma-joined (default: demo for the demo dataset, else val_unseen)")
    p.add_argument("--data-dir", type=Path, default=None, help="data directory (default: $MAPGPT_DATA, else the embedded demo)")


def add_agent_args(g) -> None:
    """The MapGPT agent's settings: shared by run and make-data, so training prompts are the run's."""
    g.add_argument("--backend", default="llama-cpp", choices=["llama-cpp", "transformers", "openai", "scripted", "rule"])
    g.add_argument("--model", default=None, help="registry name or path (default: the registry's default for the backend)")
    g.add_argument("--script", type=Path, default=None, help="answers for --backend scripted (JSON list, or object of lists by episode id)")
    g.add_argument("--system", default="two-stage", choices=["two-stage", "one-stage"])
    g.add_argument("--prompts", type=Path, default=None, help="a folder of prompt templates (default: prompts/)")
    g.add_argument("--grammars", type=Path, default=None, help="a folder of grammar templates (default: grammars/)")
    g.add_argument("--captions", type=Path, default=None, help="captions JSON (default: <data>/captions.json when present)")
    g.add_argument("--objects", default="auto", choices=["auto", "bboxes", "captions", "none"],
                   help="the object list a two-stage observation names: the captions file's own (imported from a "
                        "release) where it has them, else BBoxes.json (auto); or one of them, or none")
    g.add_argument("--image-root", type=Path, default=None, help="images for the one-stage system (default: <data>/images)")
    g.add_argument("--no-map", action="store_true", help="ablation: no trajectory, map or supplementary info")
    g.add_argument("--no-planning", action="store_true", help="ablation: no adaptive planning")
    g.add_argument("--map-format", default="topological", choices=["topological", "coordinates"])
    g.add_argument("--global-actions", action="store_true", help="ghost places join the action space")
    g.add_argument("--stop-after", type=bounded(int, 0), default=3, help="no stop option before this step")
    g.add_argument("--response-format", default="text", choices=["text", "json"])
    g.add_argument("--options-layout", default="list", choices=["list", "lines"],
                   help="action options as the reference prints them (a Python list on one line) or one per line")
    g.add_argument("--no-grammar", action="store_true", help="unconstrained decoding (parse failures are counted)")
    g.add_argument("--temperature", type=bounded(float, 0.0, 100.0), default=0.0)
    g.add_argument("--max-tokens", type=POSITIVE, default=1000, help="answer token limit without a grammar (the reference's 1000)")
    g.add_argument("--thought-chars", type=bounded(int, 1, 100_000), default=1000, help="longest Thought the grammar allows (the paper's run 600-900)")
    g.add_argument("--planning-chars", type=bounded(int, 1, 100_000), default=600, help="longest New Planning the grammar allows")
    g.add_argument("--max-images", type=POSITIVE, default=None, help="one-stage: at most N images a step (default: all, as the reference)")
    g.add_argument("--over-max-images", default="drop", choices=["drop", "stop"],
                   help="past --max-images: leave out the oldest visited places' images, or stop as the reference does with GPT-4o")
    g.add_argument("--n-ctx", type=bounded(int, 256), default=None, help="context size (default: the registry's)")
    g.add_argument("--threads", type=POSITIVE, default=None)
    g.add_argument("--grammar-engine", default="llguidance", choices=["llguidance", "gbnf"], help="llama.cpp constraint engine")
    g.add_argument("--forced-tokens", default="one-at-a-time", choices=["one-at-a-time", "batch"],
                   help="in-process backends: evaluate the tokens a grammar forces one at a time (a constrained answer "
                        "is then the unconstrained one wherever the grammar refuses nothing) or in one batch (a little "
                        "faster; near-tied greedy choices may go the other way; every run before this setting)")
    g.add_argument("--weight-layout", default="plain", choices=["plain", "repacked"],
                   help="llama.cpp text models: plain (answers independent of --parallel) or llama.cpp's CPU repacking "
                        "(faster prompts on some CPUs; --parallel 1 only)")
    g.add_argument("--stop-bias", type=bounded(float, -50.0, 50.0), default=0.0, metavar="NATS",
                   help="the navigators trained here: add NATS to the logits of the tokens that begin the stop's "
                        "Thought opening ('I have followed the whole instruction') where stop is offered "
                        "(mapgpt_local/navigator/stop_bias.py); in-process backends, text answers")
    g.add_argument("--action-scores", action="store_true", help="record each option letter's probability at 'Action:'")
    g.add_argument("--lora", type=Path, default=None,
                   help="a LoRA adapter: its GGUF for llama-cpp, its peft folder for transformers (see train, export-lora)")
    g.add_argument("--mmproj", type=Path, default=None, help="multimodal projector GGUF (llama.cpp, one-stage)")
    g.add_argument("--chat-format", default=None, help="override the registry's chat_format (e.g. llava-1-5 with --mmproj)")


def add_server_args(g) -> None:
    g.add_argument("--base-url", default=None, help="the server's API root, e.g. http://127.0.0.1:8080/v1")
    g.add_argument("--api-key", default=None, help="bearer token (default: $OPENAI_API_KEY); never written to the run")
    g.add_argument("--server-dialect", default="auto",
                   choices=["auto", "llama-cpp", "llama-cpp-python", "vllm", "sglang", "openai"],
                   help="how the server takes the answer constraint (auto: ask the server what it is)")
    g.add_argument("--endpoint", default="chat", choices=["chat", "completion"])
    g.add_argument("--request-timeout", type=bounded(float, 1.0), default=300.0, help="seconds per request")
    g.add_argument("--retries", type=bounded(int, 0, 20), default=4,
                   help="retries on connection errors, timeouts, 429 and 5xx (backoff 0.5 s doubling)")


def default_split(dataset: str, split: str | None) -> str:
    return split or ("demo" if dataset == "demo" else "val_unseen")


def print_metrics(metrics: dict, out=None) -> None:
    out = out or sys.stdout
    from ..metrics import METRICS

    for key in METRICS:
        if key in metrics:
            value = metrics[key]
            print(f"  {key:<20} {value:.4g}" if isinstance(value, float) else f"  {key:<20} {value}", file=out)


def add_selection_args(p: argparse.ArgumentParser) -> None:
    """Which episodes of the split: the same selection for run and make-data."""
    p.add_argument("--sample", type=POSITIVE, default=None, help="N seeded-random episodes")
    p.add_argument("--per-scene", type=POSITIVE, default=None, help="K seeded-random instructions per scan")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--limit", type=POSITIVE, default=None, help="the first N episodes after sampling")
    p.add_argument("--scans", default=None, help="only these scans' episodes (comma-joined), before sampling")


def scan_list(text: str | None) -> list[str] | None:
    return [s for s in text.split(",") if s] if text else None
