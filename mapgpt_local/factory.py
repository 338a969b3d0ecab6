"""Builds the agent and backend a command line asks for."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from .agents import BASELINES
from .data.datasets import DataDir
from .errors import MapGPTError


def build_backend(args):
    name = args.backend
    if name == "scripted":
        from .llm.simple import ScriptedBackend

        if args.script is None:
            raise MapGPTError("--backend scripted needs --script FILE")
        return ScriptedBackend.from_file(args.script)
    if name == "rule":
        from .llm.simple import RuleBackend

        return RuleBackend()
    from .llm.registry import ModelRegistry

    spec = ModelRegistry.load().resolve(args.model, backend=name)
    if args.chat_format:
        spec = dataclasses.replace(spec, chat_format=args.chat_format)
    if name == "llama-cpp":
        from .llm.llama_cpp import LlamaCppBackend

        return LlamaCppBackend.from_spec(spec, n_ctx=args.n_ctx, threads=args.threads, seed=args.seed,
                                         grammar_engine=args.grammar_engine, grammar_dir=args.grammars,
                                         action_scores=args.action_scores, mmproj=args.mmproj)
    if name == "transformers":
        from .llm.hf import TransformersBackend

        return TransformersBackend.from_spec(spec, n_ctx=args.n_ctx, grammar_dir=args.grammars,
                                             action_scores=args.action_scores)
    raise MapGPTError(f"unknown backend {name!r}")


def build_agent(args, data: DataDir):
    """The agent, and the function that adds its run-level figures to metrics.json."""
    if args.agent != "mapgpt":
        cls = BASELINES[args.agent]
        return (cls(seed=args.seed) if args.agent == "random" else cls()), None

    from .mapgpt import MapGPTAgent, MapGPTConfig, PromptSettings, PromptTemplates, summarize_runs
    from .observe import Observer

    one_stage = args.system == "one-stage"
    image_root = None
    if one_stage:
        image_root = args.image_root or data.root / "images"
        if not Path(image_root).is_dir():
            raise MapGPTError(f"--system one-stage needs images: {image_root} does not exist (pass --image-root)")
    observer = Observer.from_data(data, captions=args.captions, image_root=image_root)
    config = MapGPTConfig(
        prompt=PromptSettings(
            one_stage=one_stage,
            use_map=not args.no_map,
            use_planning=not args.no_planning,
            map_format=args.map_format,
            global_actions=args.global_actions,
            response_format=args.response_format,
        ),
        stop_after=args.stop_after,
        constrained=not args.no_grammar,
        max_tokens=args.max_tokens,
        temperature=args.temperature,
        seed=args.seed,
        thought_chars=args.thought_chars,
        planning_chars=args.planning_chars,
        max_images=args.max_images,
        over_max_images=args.over_max_images,
    )
    agent = MapGPTAgent(build_backend(args), observer, PromptTemplates.load(args.prompts), config)
    return agent, summarize_runs


RUN_KEYS = ("dataset", "agent", "sample", "per_scene", "seed", "limit", "max_actions", "backend", "model", "system",
            "no_map", "no_planning", "map_format", "global_actions", "stop_after", "response_format", "no_grammar",
            "temperature", "max_tokens", "thought_chars", "planning_chars", "grammar_engine", "max_images",
            "over_max_images")


def run_config(args, data: DataDir, split: str) -> dict:
    """The settings a run directory is tied to (a resume must match them)."""
    config = {k: getattr(args, k) for k in RUN_KEYS}
    config.update(split=split, data_dir=str(data.root.resolve()))
    for k in ("script", "prompts", "grammars", "captions", "image_root"):
        value = getattr(args, k)
        config[k] = str(value) if value is not None else None
    return config
