"""Where a run with the grammar and the same run without it part, and why.

    python eval/grammar_numerics.py WITH_RUN WITHOUT_RUN [--steps 24] [--threads 1]
                                    [--output eval/results/grammar_numerics.md]

Both runs must be greedy (temperature 0) llama.cpp runs of one model and adapter
that differ only in ``--no-grammar``. Three things are measured:

1. Would the grammar have let every unconstrained answer of WITHOUT_RUN through
   (the answer pattern, its field bounds and one of the offered letters)? If so, the
   grammar never had a token to refuse, and greedy decoding under it would write the
   same answers on the same logits.
2. For every episode both runs finished: the first step whose answers differ (the
   prompts up to and at that step are checked equal) and the field where they part.
3. The first ``--steps`` of those steps, decoded again from their prompt three ways:
   with the grammar and ``--forced-tokens batch`` (the tokens it forces, such as
   ``\\nDistance: ``, evaluated in one batch, as every run before that setting
   did), without it (every token evaluated alone), and with the grammar and
   ``--forced-tokens one-at-a-time``. Each answer is compared with the recorded ones.

Writes a Markdown page with the command, code, machine and date.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import sys
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapgpt_local.decoding.constraint import AnswerConstraint, render_regex  # noqa: E402
from mapgpt_local.llm.prefill import common_prefix  # noqa: E402
from mapgpt_local.mapgpt import MapGPTConfig, PromptSettings  # noqa: E402
from mapgpt_local.provenance import code_version, describe  # noqa: E402

FIELDS = ("Thought", "Distance", "New Planning", "Action")


def episodes(run: Path) -> dict[str, dict]:
    return {log.stem: json.loads(log.read_text()) for log in sorted((run / "episodes").glob("*.json"))}


def constraint_of(step: dict, config: dict) -> AnswerConstraint:
    """The constraint the run put on this step, from its config.json (which has no
    distance bound: that is not a run option, so the agent's own default)."""
    settings = MapGPTConfig(prompt=PromptSettings(use_planning=not config["no_planning"],
                                                  response_format=config["response_format"]),
                            thought_chars=config["thought_chars"], planning_chars=config["planning_chars"])
    return settings.answer_constraint(o["label"] for o in step["options"])


def grammar_admits(answer: str, c: AnswerConstraint) -> bool:
    """The answer matches the grammar's pattern with every field within its bound."""
    import re

    if re.fullmatch(render_regex(c), answer) is None:
        return False
    bounds = {"Thought": c.thought_chars, "Distance": c.distance_chars, "New Planning": c.planning_chars}
    for line in answer.split("\n"):
        name, _, value = line.partition(": ")
        if name in bounds and len(value) > bounds[name]:
            return False
    return True


def field_at(answer: str, position: int) -> str:
    """The field of the answer that holds character ``position``."""
    current = FIELDS[0]
    offset = 0
    for line in answer.split("\n"):
        for name in FIELDS:
            if line.startswith(name + ":"):
                current = name
        if position <= offset + len(line):
            return current
        offset += len(line) + 1
    return current


def parting_steps(with_eps: dict, without_eps: dict) -> tuple[list[tuple[str, int]], int]:
    """(episode, step) of the first differing answer of each common episode, in id
    order, and how many common episodes never part."""
    parted, same = [], 0
    for eid in sorted(set(with_eps) & set(without_eps)):
        a, b = with_eps[eid]["steps"], without_eps[eid]["steps"]
        for k in range(min(len(a), len(b))):
            if a[k]["prompt"] != b[k]["prompt"] or with_eps[eid]["system"] != without_eps[eid]["system"]:
                raise SystemExit(f"episode {eid}: the prompts differ at step {k} before any answer did")
            if a[k]["raw"] != b[k]["raw"]:
                parted.append((eid, k))
                break
        else:
            same += 1
    return parted, same


def load_backend(config: dict, threads: int):
    from mapgpt_local.llm import llama_cpp
    from mapgpt_local.llm.registry import ModelRegistry

    if config["backend"] != "llama-cpp" or config["temperature"] != 0:
        raise SystemExit("both runs must be greedy llama-cpp runs")
    from mapgpt_local.locations import local_path

    # the recorded paths are portable: the registry name, else the files as this machine has them
    spec = ModelRegistry.load().resolve(config.get("model_name") or config["model"]
                                        or local_path(config["model_path"]), backend="llama-cpp")
    lora = local_path(config["lora_path"]) if config.get("lora") else None
    return llama_cpp.load(spec, n_ctx=config["n_ctx"], threads=threads, seed=config["seed"],
                          grammar_engine=config["grammar_engine"], lora=lora,
                          weight_layout=config.get("weight_layout", "plain"))


def decode(backend, request, forced_tokens: str) -> tuple[str, float]:
    """The answer, and the seconds spent generating it (its prompt's evaluation left out)."""
    backend.forced_tokens = forced_tokens
    completion = backend.complete(request)
    return completion.text, completion.seconds - completion.prefill_seconds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("with_run", type=Path)
    parser.add_argument("without_run", type=Path)
    parser.add_argument("--steps", type=int, default=24, help="parting steps to decode again")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--output", type=Path, default=ROOT / "eval" / "results" / "grammar_numerics.md")
    args = parser.parse_args()
    from mapgpt_local.llm.base import CompletionRequest
    from mapgpt_local.rundir import read_config

    with_cfg, without_cfg = read_config(args.with_run), read_config(args.without_run)
    differing = sorted(k for k in set(with_cfg) | set(without_cfg)
                       if k not in ("no_grammar", "code") and with_cfg.get(k) != without_cfg.get(k))
    if with_cfg.get("no_grammar") or not without_cfg.get("no_grammar") or differing:
        raise SystemExit(f"{args.with_run} must be the grammar's run and {args.without_run} the same run with "
                         f"--no-grammar (settings that differ: {differing or 'no_grammar'})")
    with_eps, without_eps = episodes(args.with_run), episodes(args.without_run)

    free_steps = [(s, constraint_of(s, without_cfg)) for e in without_eps.values() for s in e["steps"]]
    admitted = sum(grammar_admits(s["raw"], c) for s, c in free_steps)
    parted, same = parting_steps(with_eps, without_eps)
    fields: dict[str, int] = {}
    for eid, k in parted:
        a, b = with_eps[eid]["steps"][k]["raw"], without_eps[eid]["steps"][k]["raw"]
        name = field_at(a, common_prefix(a, b))
        fields[name] = fields.get(name, 0) + 1

    backend = load_backend(with_cfg, args.threads) if args.steps > 0 else None
    rows = []
    for eid, k in parted[: args.steps]:
        step = with_eps[eid]["steps"][k]
        c = constraint_of(step, with_cfg)
        request = CompletionRequest(system=with_eps[eid]["system"], user=step["prompt"], constraint=c,
                                    max_tokens=with_cfg["max_tokens"], temperature=0.0, seed=with_cfg["seed"] + k)
        batched, t_batched = decode(backend, request, "batch")
        free, t_free = decode(backend, dataclasses.replace(request, constraint=None), "one-at-a-time")
        single, t_single = decode(backend, request, "one-at-a-time")
        recorded_g, recorded_n = step["raw"], without_eps[eid]["steps"][k]["raw"]
        rows.append(dict(episode=eid, step=k, batched_is_recorded=batched == recorded_g,
                         free_is_recorded=free == recorded_n, single_is_free=single == free,
                         single_is_batched=single == batched, t_batched=t_batched, t_free=t_free, t_single=t_single))
        print(f"{eid} step {k}: batched=recorded {rows[-1]['batched_is_recorded']}, free=recorded "
              f"{rows[-1]['free_is_recorded']}, one-at-a-time=free {rows[-1]['single_is_free']}", flush=True)

    common = len(set(with_eps) & set(without_eps))
    lines = [
        "# Where the grammar's run and the unconstrained run part",
        "",
        f"- command: `{shlex.join(['python', 'eval/grammar_numerics.py'] + sys.argv[1:])}`",
        f"- code: {describe(code_version())}",
        f"- runs: `{args.with_run}` (grammar) and `{args.without_run}` (`--no-grammar`), model "
        f"`{with_cfg.get('model_name') or with_cfg['model'] or with_cfg['model_path']}`, LoRA `{with_cfg['lora_path']}`, "
        "temperature 0, "
        f"`--forced-tokens {with_cfg['forced_tokens']}`",
        f"- date: {date.today().isoformat()}; decoding at {args.threads} thread(s)",
        f"- machine: {platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}",
        "",
        f"1. The grammar would have admitted {admitted} of the {len(free_steps)} unconstrained answers "
        "(pattern, field bounds, an offered letter).",
        f"2. Of the {common} episodes both runs finished, {same} never part"
        + (f"; the other {len(parted)} part first in the field "
           + ", ".join(f"{name} {n}" for name, n in sorted(fields.items(), key=lambda x: -x[1])) if parted else "")
        + ".",
    ]
    if rows:
        lines += decoded_again(rows)
    args.output.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")
    return 0


def decoded_again(rows: list[dict]) -> list[str]:
    def count(key):
        return sum(r[key] for r in rows)

    def mean(key):
        return sum(r[key] for r in rows) / len(rows)

    lines = [
        f"3. The first {len(rows)} parting steps decoded again from their prompts:",
        "",
        "| decoding | answers equal to | count | s/answer (prompt left out) |",
        "|---|---|---|---|",
        f"| grammar, `--forced-tokens batch` | the grammar run's record | {count('batched_is_recorded')}/{len(rows)} | {mean('t_batched'):.2f} |",
        f"| no grammar | the unconstrained run's record | {count('free_is_recorded')}/{len(rows)} | {mean('t_free'):.2f} |",
        f"| grammar, `--forced-tokens one-at-a-time` | the unconstrained answer | {count('single_is_free')}/{len(rows)} | {mean('t_single'):.2f} |",
        f"| grammar, `--forced-tokens one-at-a-time` | the batched grammar answer | {count('single_is_batched')}/{len(rows)} | - |",
        "",
        "| episode | step | batched = record | free = record | one at a time = free |",
        "|---|---|---|---|---|",
    ]
    return lines + [f"| {r['episode']} | {r['step']} | {r['batched_is_recorded']} | {r['free_is_recorded']} | "
                    f"{r['single_is_free']} |" for r in rows]


if __name__ == "__main__":
    raise SystemExit(main())
