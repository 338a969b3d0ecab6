"""Commands that run agents and score them: run, score, merge, models."""

from __future__ import annotations

import time
from pathlib import Path

from ..errors import MapGPTError
from .options import (POSITIVE, add_agent_args, add_data_args, add_selection_args, add_server_args, bounded,
                      default_split, print_metrics, shard_spec)


def add_commands(sub) -> dict:
    run = sub.add_parser("run", help="run an agent over episodes and score it")
    add_data_args(run)
    run.add_argument("--agent", default="mapgpt", choices=["mapgpt", "oracle", "shortest", "random"])
    add_selection_args(run)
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

    score = sub.add_parser("score", help="score a standard R2R-format submission file")
    add_data_args(score)
    score.add_argument("submission", type=Path)
    score.add_argument("--per-episode", type=Path, default=None, help="also write per-episode scores (JSONL)")

    merge = sub.add_parser("merge", help="combine the shard directories of one run (run --shard I/K)")
    merge.add_argument("run_dirs", type=Path, nargs="+")
    merge.add_argument("--output", type=Path, required=True, help="a new run directory for the merged run")

    models = sub.add_parser("models", help="list the model registry and what is available here")
    models.add_argument("--registry", type=Path, default=None)
    return {"run": cmd_run, "score": cmd_score, "merge": cmd_merge, "models": cmd_models}


def cmd_run(args) -> int:
    import sys

    from ..data import DataDir, default_data_dir, shard_episodes
    from ..data.sampling import select_episodes
    from ..factory import build_agents, observation_warning
    from ..identity import run_identity
    from ..rundir import RunDir
    from ..runner import run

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
    RunDir(output)  # a bad --output is refused before a model is loaded
    agent, summarize = build_agents(args, data)
    warning = observation_warning(agent[0].backend, agent[0].observer) if hasattr(agent[0], "observer") else None
    if warning:
        print(warning, file=sys.stderr)
    in_flight = f", {len(agent)} in flight" if len(agent) > 1 else ""
    print(f"{len(episodes)} episodes from {data.root} ({args.dataset} {split}); agent {agent[0].name}{in_flight}; "
          f"output {output}", file=sys.stderr)
    metrics = run(data, episodes, agent, output, config=run_identity(args, data, split, agent[0]),
                  max_actions=args.max_actions, progress=not args.quiet, summarize=summarize, fail_fast=args.fail_fast)
    print(f"metrics ({output / 'metrics.json'}):")
    print_metrics(metrics)
    return 0


def cmd_score(args) -> int:
    from ..data import DataDir, default_data_dir, load_episodes
    from ..rundir import dump_json
    from ..runner import score_submission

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


def cmd_merge(args) -> int:
    from ..merge import merge_runs

    metrics = merge_runs(args.run_dirs, args.output)
    print(f"merged {len(args.run_dirs)} directories into {args.output}:")
    print_metrics(metrics)
    if metrics.get("missing"):
        shards = metrics.get("shards", {})
        lacking = f" (shards {', '.join(map(str, shards['missing']))} of {shards['of']} not given)" if shards.get("missing") else ""
        print(f"  {metrics['missing']} selected episodes are not finished in these directories{lacking}")
    return 0


def cmd_models(args) -> int:
    from ..llm.registry import ModelRegistry

    for line in ModelRegistry.load(args.registry).describe():
        print(line)
    return 0
