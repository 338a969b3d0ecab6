"""Command line: argument parsing only; the work is in runner, agents and llm."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from .errors import MapGPTError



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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mapgpt-local", description="MapGPT vision-and-language navigation with local models.")
    sub = parser.add_subparsers(dest="command")

    run = sub.add_parser("run", help="run an agent over episodes and score it")
    add_data_args(run)
    run.add_argument("--agent", default="mapgpt", choices=["mapgpt", "oracle", "shortest", "random"])
    run.add_argument("--sample", type=POSITIVE, default=None, help="N seeded-random episodes")
    run.add_argument("--per-scene", type=POSITIVE, default=None, help="K seeded-random instructions per scan")
    run.add_argument("--seed", type=SEED, default=0)
    run.add_argument("--limit", type=POSITIVE, default=None, help="the first N episodes after sampling")
    run.add_argument("--scans", default=None, help="only these scans' episodes (comma-joined), before sampling")
    run.add_argument("--shard", type=shard_spec, default=None, metavar="I/K",
                     help="run the I-th of K parts of the selected episodes (by episode id; combine with merge)")
    run.add_argument("--output", type=Path, default=None, help="run directory (default: a new runs/<dataset>-<split>-<agent>-<time>/)")
    run.add_argument("--max-actions", type=POSITIVE, default=15)
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--parallel", type=bounded(int, 1, 64), default=1, metavar="N",
                     help="episodes in flight at once (results do not depend on it)")
    run.add_argument("--fail-fast", action="store_true",
                     help="stop at the first episode that fails (default: record it in failures.jsonl and go on)")
    add_agent_args(run.add_argument_group("MapGPT agent"))
    add_server_args(run.add_argument_group("--backend openai (any OpenAI-compatible server)"))

    make = sub.add_parser("make-data", help="training data: the prompts run sends in the states episodes visit, "
                                            "with the expert's answers (JSONL)")
    add_data_args(make)
    make.set_defaults(agent="mapgpt", parallel=1)
    make.add_argument("--sample", type=POSITIVE, default=None, help="N seeded-random episodes")
    make.add_argument("--per-scene", type=POSITIVE, default=None, help="K seeded-random instructions per scan")
    make.add_argument("--seed", type=SEED, default=0)
    make.add_argument("--limit", type=POSITIVE, default=None, help="the first N episodes after sampling")
    make.add_argument("--scans", default=None, help="only these scans' episodes (comma-joined), before sampling")
    make.add_argument("--output", type=Path, required=True, help="folder for train.jsonl, heldout.jsonl, summary.json")
    make.add_argument("--variants", default="map,no-map",
                      help="prompt variants, comma-joined: map, no-map, no-planning (the first decides the states)")
    make.add_argument("--detour", type=bounded(float, 0.0, 1.0), default=0.2,
                      help="chance a step executes a seeded non-expert move (off-path states; labels stay the expert's)")
    make.add_argument("--student", action="store_true",
                      help="DAgger: the backend's model (with --lora) acts when the expert does not (see --beta)")
    make.add_argument("--beta", type=bounded(float, 0.0, 1.0), default=0.5, help="with --student: the chance the expert acts")
    make.add_argument("--holdout-scans", type=bounded(int, 0), default=0,
                      help="K seeded scans whose states go to heldout.jsonl (validation) instead of train.jsonl")
    make.add_argument("--max-actions", type=POSITIVE, default=15)
    make.add_argument("--quiet", action="store_true", help="no progress bar")
    add_agent_args(make.add_argument_group("MapGPT agent (as run; the backend's model sizes the prompts)"))
    add_server_args(make.add_argument_group("--backend openai"))

    tr = sub.add_parser("train", help="LoRA-train a navigator on make-data rows (transformers + peft, CPU; resumable)")
    tr.add_argument("--data", type=Path, required=True, nargs="+", metavar="FOLDER",
                    help="make-data folders (train.jsonl; the first one's heldout.jsonl validates): several "
                         "train on all their rows, in the order given (a DAgger round with the rounds before it)")
    tr.add_argument("--init-adapter", type=Path, default=None, metavar="ADAPTER",
                    help="start from this LoRA (a peft folder, e.g. <output>/adapter, or a LoRA GGUF such as "
                         "models/gemma3-270m-nav/adapter.gguf) instead of peft's initialisation; same --rank, --alpha")
    tr.add_argument("--output", type=Path, required=True, help="training folder (resumed when it holds a checkpoint)")
    tr.add_argument("--model", default=None, help="transformers registry name or path of a base model (default: the registry's base, gemma3-270m-hf, from the GGUF)")
    tr.add_argument("--variant", default="map", help="the make-data variant to train on (map, no-map, no-planning)")
    tr.add_argument("--steps", type=POSITIVE, default=100, help="optimizer steps in all (pieces included)")
    tr.add_argument("--batch", type=POSITIVE, default=8, help="rows per optimizer step (gradients accumulated)")
    tr.add_argument("--lr", type=bounded(float, 1e-7, 1.0), default=2e-4)
    tr.add_argument("--rank", type=POSITIVE, default=8, help="LoRA rank")
    tr.add_argument("--alpha", type=POSITIVE, default=16, help="LoRA alpha (scale alpha/rank)")
    tr.add_argument("--precision", default="bfloat16", choices=["float32", "bfloat16"],
                    help="bfloat16: CPU autocast (the default: it trains as float32 does, faster; "
                         "eval/results/training_precision.md)")
    tr.add_argument("--max-rows", type=POSITIVE, default=None, help="train on the first N rows (by id) only")
    tr.add_argument("--decision-weight", type=bounded(float, 0.0, 1000.0), default=1.0, metavar="W",
                    help="loss weight of the tokens that make the choice (the chosen place's number, the action "
                         "letter); every other answer token weighs 1")
    tr.add_argument("--seed", type=SEED, default=0)
    tr.add_argument("--checkpoint-every", type=POSITIVE, default=25, help="steps between checkpoints (and validations)")
    tr.add_argument("--val-rows", type=bounded(int, 0), default=16, help="held-out rows for the validation loss")
    tr.add_argument("--time-budget", type=bounded(float, 0.1), default=None, metavar="MIN",
                    help="stop after a checkpoint once this many minutes have passed (rerun to resume)")
    tr.add_argument("--stop-at", type=POSITIVE, default=None, help="end this piece after step N (rerun to resume)")
    tr.add_argument("--threads", type=POSITIVE, default=None, help="torch threads (default: all cores)")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")

    ex = sub.add_parser("export-lora", help="a trained adapter (peft folder) as a llama.cpp LoRA GGUF for run --lora")
    ex.add_argument("adapter", type=Path, help="the peft adapter folder (train writes <output>/adapter)")
    ex.add_argument("--base", default=None, help="the llama-cpp model it was trained on: registry name or GGUF path "
                                                 "(default: the registry's llama-cpp base, gemma3-270m)")
    ex.add_argument("--output", type=Path, required=True, help="the LoRA GGUF to write")
    ex.add_argument("--dtype", default="f32", choices=["f32", "f16"], help="tensor type (f16: half the size)")

    views = sub.add_parser("views", help="render the 36 views of every viewpoint from Matterport3D skyboxes (one-stage images)")
    views.add_argument("--data-dir", type=Path, default=None,
                       help="data directory whose connectivity lists the viewpoints and their poses (default: $MAPGPT_DATA)")
    views.add_argument("--matterport", type=Path, required=True,
                       help="the Matterport3D release: <scan>/matterport_skybox_images/<viewpoint>_skybox_small.jpg")
    views.add_argument("--output", type=Path, required=True, help="images folder: <scan>/<viewpoint>/<view>.jpg")
    views.add_argument("--scans", default=None, help="comma-separated scans (default: every scan with skyboxes)")
    views.add_argument("--workers", type=POSITIVE, default=None, help="processes (default: this process's cores)")
    views.add_argument("--quiet", action="store_true", help="no progress bar")

    caption = sub.add_parser("caption", help="caption the rendered views with a transformers model (two-stage captions.json)")
    caption.add_argument("--data-dir", type=Path, default=None, help="data directory whose connectivity lists the viewpoints")
    caption.add_argument("--images", type=Path, required=True, help="the views: <scan>/<viewpoint>/<view>.jpg")
    caption.add_argument("--model", type=Path, required=True, help="a transformers image-to-text model folder (BLIP, BLIP-2, ...)")
    caption.add_argument("--output", type=Path, required=True, help="captions.json to write (resumed when it exists)")
    caption.add_argument("--scans", default=None, help="comma-separated scans (default: every scan with images)")
    caption.add_argument("--all-views", action="store_true", help="all 36 views (default: the views a run shows)")
    caption.add_argument("--prompt", default=None, help="a text prompt for models that take one (Florence-2, VLMs)")
    caption.add_argument("--batch-size", type=POSITIVE, default=8)
    caption.add_argument("--max-new-tokens", type=POSITIVE, default=30)
    caption.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    caption.add_argument("--quiet", action="store_true", help="no progress bar")

    score = sub.add_parser("score", help="score a standard R2R-format submission file")
    add_data_args(score)
    score.add_argument("submission", type=Path)
    score.add_argument("--per-episode", type=Path, default=None, help="also write per-episode scores (JSONL)")

    merge = sub.add_parser("merge", help="combine the shard directories of one run (run --shard I/K)")
    merge.add_argument("run_dirs", type=Path, nargs="+")
    merge.add_argument("--output", type=Path, required=True, help="a new run directory for the merged run")

    report = sub.add_parser("report", help="runs side by side: the paper's columns, intervals, paired differences")
    report.add_argument("run_dirs", type=Path, nargs="+")
    report.add_argument("--format", default="md", choices=["md", "csv", "json"])
    report.add_argument("--output", type=Path, default=None, help="write here instead of printing")
    report.add_argument("--plot", type=Path, default=None, help="also a PNG of SR and SPL per run with intervals")
    report.add_argument("--bootstrap", type=bounded(int, 100), default=2000, help="bootstrap resamples")
    report.add_argument("--seed", type=SEED, default=0, help="bootstrap seed")

    plot = sub.add_parser("plot", help="PNG pictures of a run's episodes on their navigation graph")
    plot.add_argument("run_dir", type=Path)
    plot.add_argument("instr_ids", nargs="*", help="episode ids (default: every episode of the run)")
    plot.add_argument("--grid", action="store_true", help="also one page with every episode")
    plot.add_argument("--output", type=Path, required=True, help="folder for the PNG files")
    plot.add_argument("--data-dir", type=Path, default=None, help="the run's data directory, if it moved")

    view = sub.add_parser("view", help="one self-contained HTML page to browse a run")
    view.add_argument("run_dir", type=Path)
    view.add_argument("--output", type=Path, default=None, help="HTML file (default: RUN_DIR/view.html)")
    view.add_argument("--data-dir", type=Path, default=None, help="the run's data directory, if it moved")

    replay = sub.add_parser("replay", help="reprint a MapGPT episode step by step")
    replay.add_argument("run_dir", type=Path)
    replay.add_argument("instr_id", nargs="?", default=None, help="episode id (default: the first in the run)")
    replay.add_argument("--full", action="store_true", help="print the whole prompt of each step")

    models = sub.add_parser("models", help="list the model registry and what is available here")
    models.add_argument("--registry", type=Path, default=None)
    return parser


def default_split(dataset: str, split: str | None) -> str:
    return split or ("demo" if dataset == "demo" else "val_unseen")


def print_metrics(metrics: dict, out=None) -> None:
    out = out or sys.stdout
    from .metrics import METRICS

    for key in METRICS:
        if key in metrics:
            value = metrics[key]
            print(f"  {key:<20} {value:.4g}" if isinstance(value, float) else f"  {key:<20} {value}", file=out)


def cmd_run(args) -> int:
    from .data import DataDir, default_data_dir, shard_episodes
    from .data.sampling import select_episodes
    from .factory import build_agents
    from .identity import run_identity

    data = DataDir(args.data_dir or default_data_dir())
    split = default_split(args.dataset, args.split)
    episodes = select_episodes(data, args.dataset, split, sample=args.sample, per_scene=args.per_scene,
                               seed=args.seed, limit=args.limit, scans=args.scans)
    if args.shard:
        episodes = shard_episodes(episodes, *args.shard)
        if not episodes:
            raise MapGPTError(f"shard {args.shard[0]}/{args.shard[1]} holds none of the selected episodes")
    shard = f"-shard{args.shard[0]}of{args.shard[1]}" if args.shard else ""
    output = args.output or Path("runs") / f"{args.dataset}-{split.replace(',', '+')}-{args.agent}{shard}-{time.strftime('%Y%m%d-%H%M%S')}"
    from .rundir import RunDir

    RunDir(output)  # a bad --output is refused before a model is loaded
    agent, summarize = build_agents(args, data)
    from .runner import run

    in_flight = f", {len(agent)} in flight" if len(agent) > 1 else ""
    print(f"{len(episodes)} episodes from {data.root} ({args.dataset} {split}); agent {agent[0].name}{in_flight}; "
          f"output {output}", file=sys.stderr)
    metrics = run(data, episodes, agent, output, config=run_identity(args, data, split, agent[0]),
                  max_actions=args.max_actions, progress=not args.quiet, summarize=summarize, fail_fast=args.fail_fast)
    print(f"metrics ({output / 'metrics.json'}):")
    print_metrics(metrics)
    return 0


def cmd_make_data(args) -> int:
    import dataclasses

    from .data import DataDir, default_data_dir
    from .data.sampling import select_episodes
    from .factory import build_agent, build_backend
    from .identity import run_identity
    from .navigator.make_data import make_data, variant_settings
    from .navigator.teacher import TeacherBackend

    data = DataDir(args.data_dir or default_data_dir())
    split = args.split or ("demo" if args.dataset == "demo" else "train")
    if "val_unseen" in split.split(","):
        raise MapGPTError("make-data reads training splits only: val_unseen judges the trained model")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if not variants:
        raise MapGPTError("--variants names no variant")
    episodes = select_episodes(data, args.dataset, split, sample=args.sample, per_scene=args.per_scene,
                               seed=args.seed, limit=args.limit, scans=args.scans)
    sizer = build_backend(args)
    by_id = {ep.id: ep for ep in episodes}

    def teacher():
        return TeacherBackend(data.graphs, by_id, sizer, response_format=args.response_format,
                              thought_chars=args.thought_chars, planning_chars=args.planning_chars,
                              detour=args.detour, student=sizer if args.student else None, beta=args.beta,
                              seed=args.seed)

    def build(variant, backend):
        agent, _ = build_agent(args, data, backend=backend)
        agent.config = dataclasses.replace(agent.config, prompt=variant_settings(agent.config.prompt, variant))
        backend.planning = agent.config.prompt.use_planning
        backend.use_map = agent.config.prompt.use_map
        return agent

    settings = run_identity(args, data, split, None)
    settings["context_size"] = sizer.context_size
    print(f"{len(episodes)} episodes from {data.root} ({args.dataset} {split}); variants {', '.join(variants)}; "
          f"output {args.output}", file=sys.stderr)
    summary = make_data(data, episodes, build, teacher, args.output, variants=variants, holdout=args.holdout_scans,
                        seed=args.seed, max_actions=args.max_actions, settings=settings, progress=not args.quiet)
    print(f"rows: {summary['rows']}; executed: {summary['executed']}; tokens: {summary['tokens']} "
          f"({args.output / 'summary.json'})")
    return 0


def cmd_train(args) -> int:
    from .llm import hf
    from .llm.registry import ModelRegistry
    from .navigator import train as training

    spec = ModelRegistry.load().resolve_base(args.model, backend="transformers")
    data = [d / "train.jsonl" if d.is_dir() else d for d in args.data]
    for d in data:
        if not d.is_file():
            raise MapGPTError(f"training data {d} does not exist (mapgpt-local make-data writes it)")
    if args.init_adapter is not None and not args.init_adapter.exists():
        raise MapGPTError(f"--init-adapter {args.init_adapter} does not exist")
    heldout = data[0].parent / "heldout.jsonl"
    heldout = heldout if heldout.is_file() and heldout.stat().st_size and args.val_rows else None
    path = spec.locate()
    settings = training.settings_for(data, path, init_adapter=args.init_adapter, variant=args.variant,
                                     seed=args.seed, steps=args.steps, batch=args.batch, lr=args.lr,
                                     rank=args.rank, alpha=args.alpha, precision=args.precision,
                                     max_rows=args.max_rows, decision_weight=args.decision_weight)
    training.check_settings(args.output, settings)  # a mismatch is refused before the model loads
    training.set_threads(args.threads)
    model, engine = hf.load_for_training(spec)
    summary = training.train(settings, model, engine, args.output, heldout=heldout, val_rows=args.val_rows,
                             checkpoint_every=args.checkpoint_every,
                             time_budget=args.time_budget * 60 if args.time_budget else None,
                             stop_at=args.stop_at, progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    if summary["step"] < summary["steps"]:
        print(f"stopped at step {summary['step']} of {summary['steps']} ({summary['stopped']}): "
              "rerun the same command to resume", file=sys.stderr)
    return 0


def cmd_export_lora(args) -> int:
    from .identity import file_digest
    from .llm.registry import ModelRegistry
    from .navigator.lora_gguf import export_lora

    base = ModelRegistry.load().resolve_base(args.base, backend="llama-cpp").locate()
    out = export_lora(args.adapter, base, args.output, args.dtype)
    print(f"{out} ({out.stat().st_size / 1e6:.1f} MB, sha256 {file_digest(out)[:16]}...) for {base}")
    return 0


def cmd_score(args) -> int:
    from .data import DataDir, default_data_dir, load_episodes
    from .rundir import dump_json
    from .runner import score_submission

    data = DataDir(args.data_dir or default_data_dir())
    episodes = load_episodes(data, args.dataset, default_split(args.dataset, args.split))
    metrics, scores = score_submission(data, episodes, args.submission)
    if args.per_episode:
        args.per_episode.write_text("".join(dump_json(s) + "\n" for s in scores))
    print_metrics(metrics)
    if metrics["missing"]:
        print(f"  ({metrics['missing']} episodes of the split are not in the submission; scored the {metrics['n']} that are)")
    print(dump_json(metrics))
    return 0


def cmd_views(args) -> int:
    from .data import DataDir, default_data_dir
    from .observe.render_views import render_views

    data = DataDir(args.data_dir or default_data_dir())
    scans = [s for s in args.scans.split(",") if s] if args.scans else None
    summary = render_views(data, args.matterport, args.output, scans=scans, workers=args.workers,
                           progress=not args.quiet)
    print(f"{summary['rendered']} viewpoints rendered ({summary['views']} views), {summary['skipped']} already "
          f"there, {summary['scans']} scans, into {args.output}")
    return 0


def cmd_caption(args) -> int:
    from .data import DataDir, default_data_dir
    from .observe.captioning import Captioner, caption_views

    data = DataDir(args.data_dir or default_data_dir())
    scans = [s for s in args.scans.split(",") if s] if args.scans else None
    captioner = Captioner(args.model, device=args.device, prompt=args.prompt, max_new_tokens=args.max_new_tokens)
    summary = caption_views(data, args.images, captioner, args.output, scans=scans, all_views=args.all_views,
                            batch_size=args.batch_size, progress=not args.quiet)
    print(f"{summary['captioned']} views captioned, {summary['kept']} already in {args.output} "
          f"({summary['views']} in all)")
    return 0


def cmd_merge(args) -> int:
    from .merge import merge_runs

    metrics = merge_runs(args.run_dirs, args.output)
    print(f"merged {len(args.run_dirs)} directories into {args.output}:")
    print_metrics(metrics)
    if metrics.get("missing"):
        shards = metrics.get("shards", {})
        lacking = f" (shards {', '.join(map(str, shards['missing']))} of {shards['of']} not given)" if shards.get("missing") else ""
        print(f"  {metrics['missing']} selected episodes are not finished in these directories{lacking}")
    return 0


def run_episodes(run_dir: Path, data_dir: Path | None):
    """The data directory and the episodes (by id) of a finished run, from its config.json."""
    from .data import DataDir, load_episodes
    from .rundir import read_config

    config = read_config(run_dir)
    data = DataDir(data_dir or config.get("data_dir") or ".")
    episodes = load_episodes(data, config.get("dataset", "demo"), config.get("split") or "demo")
    return data, {ep.id: ep for ep in episodes}


def cmd_report(args) -> int:
    from .report import RENDERERS, build_report

    report = build_report(args.run_dirs, samples=args.bootstrap, seed=args.seed)
    text = RENDERERS[args.format](report)
    if args.output:
        from .rundir import atomic_write_text

        atomic_write_text(args.output, text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        print(text, end="")
    if args.plot:
        from .plots import plot_summary

        print(f"wrote {plot_summary(report, args.plot)}", file=sys.stderr)
    return 0


def cmd_plot(args) -> int:
    from .plots import plot_run

    data, episodes = run_episodes(args.run_dir, args.data_dir)
    written = plot_run(args.run_dir, data, episodes, args.instr_ids, args.output, grid=args.grid)
    print(f"wrote {len(written)} pictures to {args.output}")
    return 0


def cmd_view(args) -> int:
    from .rundir import atomic_write_text
    from .view import render_view

    data, episodes = run_episodes(args.run_dir, args.data_dir)
    target = args.output or Path(args.run_dir) / "view.html"
    atomic_write_text(target, render_view(args.run_dir, data, episodes))
    print(f"wrote {target}")
    return 0


def cmd_replay(args) -> int:
    from .replay import replay

    return replay(args.run_dir, args.instr_id, full=args.full)


def cmd_models(args) -> int:
    from .llm.registry import ModelRegistry

    registry = ModelRegistry.load(args.registry)
    for line in registry.describe():
        print(line)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv or ["run"])
    if args.command is None:
        args = parser.parse_args(["run", *argv])
    try:
        commands = {"run": cmd_run, "make-data": cmd_make_data, "train": cmd_train, "export-lora": cmd_export_lora, "views": cmd_views, "caption": cmd_caption, "score": cmd_score, "merge": cmd_merge, "report": cmd_report, "plot": cmd_plot,
                    "view": cmd_view, "replay": cmd_replay, "models": cmd_models}
        return commands[args.command](args)
    except MapGPTError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.command == "train":
            print("interrupted: rerun the same command to resume from the last checkpoint", file=sys.stderr)
        else:
            print("interrupted: finished episodes are kept in the run directory; rerun the same command to resume",
                  file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
