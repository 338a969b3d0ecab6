"""Builds the backend and the agents a command line asks for."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from .agents import BASELINES
from .data.datasets import DataDir
from .errors import MapGPTError


# options that only an in-process model can use, and the words a refusal gives
_MODEL_OPTIONS = {"lora": "--lora", "mmproj": "--mmproj", "action_scores": "--action-scores",
                  "chat_format": "--chat-format", "model": "--model", "stop_bias": "--stop-bias"}


def refuse_model_options(args) -> None:
    """A policy backend (rule, scripted) has no model: an option that cannot apply
    to it is refused rather than ignored."""
    given = [flag for key, flag in _MODEL_OPTIONS.items() if getattr(args, key, None)]
    if given:
        raise MapGPTError(f"{', '.join(given)} cannot apply to --backend {args.backend}, which runs no model")


def build_backend(args):
    name = args.backend
    if name in ("scripted", "rule"):
        refuse_model_options(args)
    if name == "scripted":
        from .llm.simple import ScriptedBackend

        if args.script is None:
            raise MapGPTError("--backend scripted needs --script FILE")
        return ScriptedBackend.from_file(args.script)
    if name == "rule":
        from .llm.simple import RuleBackend

        return RuleBackend()
    if name == "openai":
        from .llm.openai_http import OpenAIBackend

        if args.action_scores:
            raise MapGPTError("--action-scores needs the logits, which --backend openai does not get")
        if args.lora:
            raise MapGPTError("--lora loads an adapter in-process: a server loads its own (llama-server --lora FILE)")
        if args.forced_tokens != "one-at-a-time":
            raise MapGPTError("--forced-tokens is for in-process decoding: a server evaluates its own way")
        if args.stop_bias:
            raise MapGPTError("--stop-bias changes the logits in-process: a server decodes its own way")
        return OpenAIBackend.connect(args.base_url, args.model, api_key=args.api_key or os.environ.get("OPENAI_API_KEY"),
                                     dialect=args.server_dialect, endpoint=args.endpoint, n_ctx=args.n_ctx,
                                     grammar_dir=args.grammars, timeout=args.request_timeout, retries=args.retries)
    from .llm.registry import ModelRegistry

    spec = ModelRegistry.load().resolve(args.model, backend=name)
    if args.stop_bias and args.response_format != "text":
        raise MapGPTError("--stop-bias reads the text answer's 'Thought:' line: it needs --response-format text")
    if args.chat_format:
        spec = dataclasses.replace(spec, chat_format=args.chat_format)
    if name == "llama-cpp":
        from .llm import llama_cpp

        n = args.parallel
        threads = args.threads
        if (args.mmproj or spec.mmproj()) and n > 1:  # one model per episode in flight: split the cores
            threads, n = threads or max(1, llama_cpp.default_threads() // n), 1
        backend = llama_cpp.load(spec, n_ctx=args.n_ctx, threads=threads, seed=args.seed,
                                 grammar_engine=args.grammar_engine, grammar_dir=args.grammars,
                                 action_scores=args.action_scores, mmproj=args.mmproj, sequences=n,
                                 weight_layout=args.weight_layout, lora=args.lora, forced_tokens=args.forced_tokens)
    elif name == "transformers":
        from .llm import hf

        backend = hf.load(spec, n_ctx=args.n_ctx, grammar_dir=args.grammars, action_scores=args.action_scores,
                          lora=args.lora, forced_tokens=args.forced_tokens)
    else:
        raise MapGPTError(f"unknown backend {name!r}")
    if args.stop_bias:  # before siblings() copy the backend's settings
        from .navigator.stop_bias import StopBias

        backend.stop_bias = StopBias(args.stop_bias)
    return backend


def observation_warning(backend, observer) -> str | None:
    """One line when the model was trained on imported observations (its registry
    record's ``training.observations``) and this run gives it no captions: it then
    reads object lists or ``<nothing recognisable>``, inputs it was not trained on."""
    trained_on = getattr(backend, "trained_on", None)
    if not trained_on or observer.captions:
        return None
    source = trained_on.get("release", trained_on) if isinstance(trained_on, dict) else trained_on
    return (f"warning: {backend.model} was trained on {source} observations, and this run has no captions "
            "(pass --captions FILE from mapgpt-local import-observations); it goes on without them")


def build_observer(args, data: DataDir):
    """What the agent sees: the captions, object lists and (one-stage) images the
    command line names. Read-only, so every agent of a run shares one."""
    from .observe import Observer

    image_root = None
    if args.system == "one-stage":
        image_root = args.image_root or data.root / "images"
        if not Path(image_root).is_dir():
            raise MapGPTError(f"--system one-stage needs images: {image_root} does not exist (pass --image-root)")
    return Observer.from_data(data, captions=args.captions, image_root=image_root, object_source=args.objects)


def build_agents(args, data: DataDir):
    """``args.parallel`` agents for that many episodes in flight, and the summarizer.

    In-process llama.cpp agents share one model and one context, a sequence each
    (a multimodal model gets one model per agent instead, the threads split between
    them); server agents each hold a client of the one server; the transformers
    backend runs one episode at a time."""
    n = args.parallel
    if n > 1 and args.agent == "mapgpt" and args.backend == "transformers":
        raise MapGPTError("--parallel runs one transformers model per episode in flight, which this backend "
                          "does not do yet: use --parallel 1, or serve the model (vLLM, SGLang) and use "
                          "--backend openai")
    if n > 1 and args.agent == "mapgpt" and args.backend == "llama-cpp" and args.weight_layout == "repacked":
        raise MapGPTError("--parallel with --weight-layout repacked would make answers depend on the episodes in "
                          "flight (repacked kernels round differently for batches): use the plain layout")
    observer = build_observer(args, data) if args.agent == "mapgpt" else None
    agent, summarize = build_agent(args, data, observer=observer)
    if n == 1 or args.agent != "mapgpt":
        return [agent] + [build_agent(args, data)[0] for _ in range(n - 1)], summarize
    if not agent.backend.capabilities.parallel:
        raise MapGPTError(f"--parallel with --backend {args.backend} needs episodes that do not share its answers"
                          + (": a script keyed by episode id (a plain list is answered in arrival order)"
                             if args.backend == "scripted" else ""))
    others = [build_agent(args, data, backend=b, observer=observer)[0] for b in agent.backend.siblings()[: n - 1]]
    more = [build_agent(args, data, observer=observer)[0] for _ in range(n - 1 - len(others))]
    return [agent] + others + more, summarize


def build_agent(args, data: DataDir, backend=None, observer=None):
    """The agent, and the function that adds its run-level figures to metrics.json.
    ``backend`` and ``observer``: shared ones (default: built from ``args``)."""
    if args.agent != "mapgpt":
        cls = BASELINES[args.agent]
        return (cls(seed=args.seed) if args.agent == "random" else cls()), None

    from .mapgpt import MapGPTAgent, MapGPTConfig, PromptSettings, PromptTemplates
    from .runlog import summarize_rows

    observer = build_observer(args, data) if observer is None else observer
    config = MapGPTConfig(
        prompt=PromptSettings(
            one_stage=args.system == "one-stage",
            use_map=not args.no_map,
            use_planning=not args.no_planning,
            map_format=args.map_format,
            global_actions=args.global_actions,
            response_format=args.response_format,
            options_layout=args.options_layout,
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
    templates = PromptTemplates.load(args.prompts)
    if config.constrained:
        check_grammars(config, args.grammars)
    agent = MapGPTAgent(backend or build_backend(args), observer, templates, config)
    return agent, summarize_rows


def check_grammars(config, grammar_dir) -> None:
    """Render every grammar file once with this run's bounds, so a broken or missing
    one stops the run before it starts, naming the file."""
    import importlib.util

    from .decoding.constraint import render_checked_gbnf, render_json_schema, render_regex

    for response_format in ("text", "json"):
        example = dataclasses.replace(config.answer_constraint("ABC"), response_format=response_format)
        if importlib.util.find_spec("llguidance") is not None:
            render_checked_gbnf(example, grammar_dir)
    render_regex(example, grammar_dir)
    render_json_schema(example, grammar_dir)
