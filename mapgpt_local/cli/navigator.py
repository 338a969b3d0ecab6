"""Commands that train a navigator: make-data, train, export-lora."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import MapGPTError
from .options import POSITIVE, SEED, add_agent_args, add_data_args, add_selection_args, add_server_args, bounded


def add_commands(sub) -> dict:
    make = sub.add_parser("make-data", help="training data: the prompts run sends in the states episodes visit, "
                                            "with the expert's answers (JSONL)")
    add_data_args(make)
    make.set_defaults(agent="mapgpt", parallel=1)
    add_selection_args(make)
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
    # the styles of navigator.expert.THOUGHT_STYLES and PLAN_STYLES, spelt out so the CLI starts without the graph code
    make.add_argument("--expert-thought", choices=("full", "short", "seen-first"), default="full",
                      help="the expert's Thought: full (what is done, what comes next, the move), short "
                           "(what comes next and the move) or seen-first (short, the chosen option's "
                           "observation before its direction and place)")
    make.add_argument("--expert-plan", choices=("next", "current-and-next"), default="next",
                      help="the expert's New Planning: next (the move, then the clause after the one it serves) "
                           "or current-and-next (the move for the clause it serves, then the one after)")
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
    tr.add_argument("--warmup", type=bounded(int, 0), default=0, metavar="N",
                    help="raise the rate linearly to --lr over the first N steps (for a run from --init-adapter, "
                         "whose optimizer starts afresh)")
    tr.add_argument("--rank", type=POSITIVE, default=8, help="LoRA rank")
    tr.add_argument("--alpha", type=POSITIVE, default=16, help="LoRA alpha (scale alpha/rank)")
    tr.add_argument("--precision", default="auto", choices=["auto", "float32", "bfloat16"],
                    help="bfloat16: CPU autocast (it trains as float32 does, faster where the CPU has native "
                         "bfloat16; eval/results/training_precision.md); auto (the default): bfloat16 on such a "
                         "CPU, else float32; a resumed run keeps the precision it recorded")
    tr.add_argument("--max-rows", type=POSITIVE, default=None, help="train on the first N rows (by id) only")
    tr.add_argument("--decision-weight", type=bounded(float, 0.0, 1000.0), default=1.0, metavar="W",
                    help="loss weight of the tokens that make the choice (the chosen place's number, the action "
                         "letter); every other answer token weighs 1")
    tr.add_argument("--stop-weight", type=bounded(float, 0.0, 1000.0), default=1.0, metavar="W",
                    help="loss weight of the rows where the expert stops, every answer token of them (one row "
                         "in seven of the captions rows; the Thought's first words tell the stop from a move)")
    tr.add_argument("--no-prompt-gradient", dest="prompt_gradient", action="store_false",
                    help="evaluate each row's prompt without gradient, so only the answer tokens carry it: "
                         "another training (the adapter is not trained through the prompt's positions), "
                         "with a backward pass over the answer only")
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
    return {"make-data": cmd_make_data, "train": cmd_train, "export-lora": cmd_export_lora}


def cmd_make_data(args) -> int:
    import dataclasses

    from ..data import DataDir, default_data_dir
    from ..data.sampling import select_episodes
    from ..factory import build_agent, build_backend, build_observer
    from ..identity import run_identity
    from ..navigator.make_data import make_data, variant_settings
    from ..navigator.teacher import TeacherBackend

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
                              thought_style=args.expert_thought, plan_style=args.expert_plan,
                              detour=args.detour,
                              student=sizer if args.student else None, beta=args.beta, seed=args.seed)

    seen = build_observer(args, data)  # one for every variant's agent

    def build(variant, backend):
        agent, _ = build_agent(args, data, backend=backend, observer=seen)
        agent.config = dataclasses.replace(agent.config, prompt=variant_settings(agent.config.prompt, variant))
        backend.planning = agent.config.prompt.use_planning
        backend.use_map = agent.config.prompt.use_map
        return agent

    settings = run_identity(args, data, split, None)
    settings["context_size"] = sizer.context_size
    # what the rows' observations were made from, for the trained model's record
    settings["observations"] = ({**seen.captions.source, "objects_used": seen.objects_used}
                                if seen.captions.source else None)
    print(f"{len(episodes)} episodes from {data.root} ({args.dataset} {split}); variants {', '.join(variants)}; "
          f"output {args.output}", file=sys.stderr)
    summary = make_data(data, episodes, build, teacher, args.output, variants=variants, holdout=args.holdout_scans,
                        seed=args.seed, max_actions=args.max_actions, settings=settings, progress=not args.quiet)
    print(f"rows: {summary['rows']}; executed: {summary['executed']}; tokens: {summary['tokens']} "
          f"({args.output / 'summary.json'})")
    return 0


def cmd_train(args) -> int:
    from ..llm import hf
    from ..llm.registry import ModelRegistry
    from ..navigator.precision import choose_precision, cpu_flags
    from ..navigator.settings import check_settings, recorded_settings, settings_for
    from ..navigator.train import set_threads, train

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
    recorded = recorded_settings(args.output)["precision"] if (args.output / "settings.json").is_file() else None
    precision, warning = choose_precision(args.precision, cpu_flags(), recorded)
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    settings = settings_for(data, path, init_adapter=args.init_adapter, variant=args.variant,
                                     seed=args.seed, steps=args.steps, batch=args.batch, lr=args.lr, warmup=args.warmup,
                                     rank=args.rank, alpha=args.alpha, precision=precision,
                                     max_rows=args.max_rows, decision_weight=args.decision_weight,
                                     prompt_gradient=args.prompt_gradient, stop_weight=args.stop_weight)
    check_settings(args.output, settings)  # a mismatch is refused before the model loads
    set_threads(args.threads)
    model, engine = hf.load_for_training(spec)
    summary = train(settings, model, engine, args.output, heldout=heldout, val_rows=args.val_rows,
                             checkpoint_every=args.checkpoint_every,
                             time_budget=args.time_budget * 60 if args.time_budget else None,
                             stop_at=args.stop_at, progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    if summary["step"] < summary["steps"]:
        print(f"stopped at step {summary['step']} of {summary['steps']} ({summary['stopped']}): "
              "rerun the same command to resume", file=sys.stderr)
    return 0


def cmd_export_lora(args) -> int:
    from ..errors import require

    require("export-lora", "train", "gguf", "safetensors")
    from ..identity import file_digest
    from ..llm.registry import ModelRegistry
    from ..navigator.lora_gguf import export_lora

    base = ModelRegistry.load().resolve_base(args.base, backend="llama-cpp").locate()
    out = export_lora(args.adapter, base, args.output, args.dtype)
    print(f"{out} ({out.stat().st_size / 1e6:.1f} MB, sha256 {file_digest(out)[:16]}...) for {base}")
    return 0
