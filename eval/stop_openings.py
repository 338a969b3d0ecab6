"""Which way a navigator leans where it could stop, from one forward pass a state.

    python eval/stop_openings.py --data DIR --adapter NAME=A.gguf [NAME=B.gguf ...] [--file heldout.jsonl]
        [--variant map] [--rows N] [--answers DIR] [--model M] [--threads N] [--runs-dir DIR] [--note TEXT] [--output FILE]

The expert's Thought opens ``I have followed the whole instruction`` where it stops
and ``Next:`` where it moves on (``mapgpt_local/navigator/expert.py``), and a trained
navigator's answer decides the stop in those first words: the Action letter follows
what the Thought began. Teacher-forced, those words are scored as a free-running
answer would meet them, since nothing before them is the model's own but the
Thought's progress clause (the full Thought's; the short one has none), taken here
from the expert. So each state that offers stop gets one margin, without generating
an answer: log p(stop opening) - log p(move opening) in nats, given the prompt,
``Thought: `` and that clause (above 0: it leans to stop), by the transformers
backend with the adapter merged (a LoRA GGUF or a peft folder, as ``run`` takes it).

Per adapter: how many of the expert's stops and of its moves lean to stop, and the
AUC of the margin between the two (0.5: it cannot tell them apart). With
``--answers DIR`` (the ``states/`` folder ``eval/navigator.py states`` keeps, one
``NAME.jsonl`` per adapter, of the same rows), its free-running answers beside: where
their Thought opened with the stop and where their action was the stop (the letter
can part from the Thought), and how often the margin's sign agreed with each. A state's margin
needs the prompt once (about 1000 tokens) and two openings of a few tokens, against
an answer of about 75 generated tokens, so an adapter is ranked without running it.
Margins are kept in ``--runs-dir``/openings/NAME.jsonl and resumed.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import re
import shlex
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapgpt_local.errors import MapGPTError  # noqa: E402
from mapgpt_local.identity import file_digest  # noqa: E402
from mapgpt_local.llm.base import stop_label  # noqa: E402
from mapgpt_local.navigator.expert import MOVE_OPENING, STOP_OPENING  # noqa: E402
from mapgpt_local.navigator.make_data import read_rows  # noqa: E402
from mapgpt_local.provenance import code_version, describe  # noqa: E402
from navigator import kept_records, named_path, row_offered  # noqa: E402  (eval/navigator.py, beside this file)

_THOUGHT = re.compile(r"^Thought: (.*)$", re.M)


def _first_opening(text: str) -> str | None:
    found = [(text.find(opening), opening) for opening in (STOP_OPENING, MOVE_OPENING) if opening in text]
    return min(found)[1] if found else None


def opening_prefix(target: str) -> tuple[str, bool]:
    """(the answer's text before its decision words: ``Thought: `` and any progress
    clause; whether the expert's Thought opens with the stop)."""
    thought = _THOUGHT.search(target)
    if thought is None:
        raise MapGPTError(f"a target without its 'Thought:' line: {target[:80]!r}")
    text = thought.group(1)
    opening = _first_opening(text)
    if opening is None:
        raise MapGPTError(f"a Thought that opens neither {STOP_OPENING!r} nor {MOVE_OPENING!r}: {text[:80]!r}")
    return target[: thought.start(1) + text.find(opening)], opening == STOP_OPENING


def opens_with_stop(answer: str) -> bool:
    """Whether an answer's Thought takes the stop's opening before the move's (an
    answer whose Thought has neither does not)."""
    thought = _THOUGHT.search(answer)
    return thought is not None and _first_opening(thought.group(1)) == STOP_OPENING


def stop_states(rows: list[dict]) -> list[dict]:
    """The rows whose options include stop."""
    return [r for r in rows if any(o.kind == "stop" for o in row_offered(r))]


def opening_samples(row: dict, engine) -> tuple:
    """The row's prompt (as the run renders it) with each opening as the target: (stop, move)."""
    from mapgpt_local.navigator.samples import Sample

    roles = {m["role"]: m["content"] for m in row["messages"]}
    prompt = tuple(engine.tokenize(engine.chat_prompt(roles.get("system", ""), roles["user"])))
    prefix, _ = opening_prefix(row["target"])

    def answer(opening: str) -> tuple[int, ...]:
        return tuple(engine.tokenizer(prefix + opening, add_special_tokens=False)["input_ids"])

    return Sample(row["id"], prompt, answer(STOP_OPENING)), Sample(row["id"], prompt, answer(MOVE_OPENING))


def margins(load, rows: list[dict], out: Path, header: dict, progress: bool = True) -> dict[str, dict]:
    """Row id -> {margin: log p(stop opening) - log p(move opening), seconds}, each row
    kept in ``out`` as it is scored (resumed; a file of another adapter or other rows
    is refused). ``load()`` gives (model, engine), called only if a row is left to score."""
    done = kept_records(out, header, "holds margins of another adapter, model or rows")
    todo = [r for r in rows if r["id"] not in done]
    if todo:
        import torch
        from tqdm import tqdm

        from mapgpt_local.navigator.loss import AnswerLoss

        model, engine = load()
        loss = AnswerLoss(model)
        with out.open("a") as sink, torch.no_grad():
            for row in tqdm(todo, desc=out.stem, unit="state", disable=not progress):
                started = time.monotonic()
                stop, move = loss.batch(list(opening_samples(row, engine)), backward=False).row_losses
                done[row["id"]] = {"id": row["id"], "margin": round(move - stop, 5),
                                   "seconds": round(time.monotonic() - started, 3)}
                sink.write(json.dumps(done[row["id"]]) + "\n")
                sink.flush()
    return {r["id"]: done[r["id"]] for r in rows}


def auc(positive: list[float], negative: list[float]) -> float | None:
    """P(a positive's score > a negative's), ties counting half."""
    if not positive or not negative:
        return None
    wins = sum((p > n) + 0.5 * (p == n) for p in positive for n in negative)
    return wins / (len(positive) * len(negative))


def free_running(rows: list[dict], answers_file: Path, adapter_sha: str | None) -> dict[str, tuple[bool, bool]] | None:
    """Row id -> (the states tool's kept answer opened its Thought with the stop, it
    took the stop option); refused if its answers were made by another adapter or lack
    one of the rows."""
    if not answers_file.is_file():
        return None
    lines = answers_file.read_text().splitlines()
    header = json.loads(lines[0])
    if header.get("lora_sha256") != adapter_sha:
        raise SystemExit(f"{answers_file}: its answers are of the adapter with sha256 {header.get('lora_sha256')}, "
                         f"not of this one ({adapter_sha})")
    answers = {d["id"]: d for d in map(json.loads, lines[1:])}
    missing = [r["id"] for r in rows if r["id"] not in answers]
    if missing:
        raise SystemExit(f"{answers_file} has no answer for {len(missing)} of the rows (first {missing[0]})")
    stops = {r["id"]: stop_label(row_offered(r)) for r in rows}
    return {i: (opens_with_stop(answers[i]["text"]), answers[i]["chosen"] == stops[i]) for i in stops}


def table(results: list[tuple[str, str, dict[str, dict], dict[str, tuple[bool, bool]] | None]],
          expert_stops: dict[str, bool]) -> list[str]:
    n_stop = sum(expert_stops.values())
    n_move = len(expert_stops) - n_stop
    lines = [f"| adapter | leans to stop at the expert's {n_stop} stops | ... where it moves (of {n_move}) | "
             "median margin at its stops, where it moves | AUC, stops against moves | free-running Thought opens with the stop: at its stops, where it moves "
             "| free-running action is the stop: at its stops, where it moves | sign agrees with the opening % "
             "| ... with the action % | s/state |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, path, scored, free in results:
        margin = {i: d["margin"] for i, d in scored.items()}
        at_stops = [m for i, m in margin.items() if expert_stops[i]]
        at_moves = [m for i, m in margin.items() if not expert_stops[i]]
        area = auc(at_stops, at_moves)
        cells = [f"{name} (`{path}`)", str(sum(m > 0 for m in at_stops)), str(sum(m > 0 for m in at_moves)),
                 ", ".join(f"{statistics.median(m):+.2f}" if m else "" for m in (at_stops, at_moves)),
                 "" if area is None else f"{area:.3f}"]
        if free is None:
            cells += ["", "", "", ""]
        else:
            for k in (0, 1):
                cells.append(f"{sum(free[i][k] for i in margin if expert_stops[i])}, "
                             f"{sum(free[i][k] for i in margin if not expert_stops[i])}")
            for k in (0, 1):
                cells.append(f"{100 * sum((margin[i] > 0) == free[i][k] for i in margin) / len(margin):.1f}")
        timed = [d["seconds"] for d in scored.values() if "seconds" in d]
        cells.append(f"{sum(timed) / len(timed):.2f}" if timed else "")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a make-data folder")
    parser.add_argument("--file", default="heldout.jsonl", help="which of its rows (heldout.jsonl, train.jsonl)")
    parser.add_argument("--variant", default="map")
    parser.add_argument("--adapter", nargs="+", type=named_path, required=True, metavar="NAME=FILE",
                        help="adapters (a LoRA GGUF or a peft folder; base: none)")
    parser.add_argument("--rows", type=int, default=None, help="only the first N states that offer stop (by id)")
    parser.add_argument("--answers", type=Path, default=None,
                        help="the states tool's kept answers (its runs-dir/states), NAME.jsonl per adapter")
    parser.add_argument("--model", default=None, help="the transformers base (default: the registry's)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "openings")
    parser.add_argument("--note", default=None)
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()

    from mapgpt_local.llm import hf
    from mapgpt_local.llm.registry import ModelRegistry
    from mapgpt_local.navigator.train import set_threads

    path = args.data / args.file
    if not path.is_file():
        raise SystemExit(f"{path}: no such file (a make-data folder holds train.jsonl and heldout.jsonl)")
    rows = sorted((r for r in read_rows(path) if r["variant"] == args.variant), key=lambda r: r["id"])
    rows = stop_states(rows)[: args.rows]
    if not rows:
        raise SystemExit(f"{path} holds no {args.variant} rows that offer stop")
    try:
        expert_stops = {r["id"]: opening_prefix(r["target"])[1] for r in rows}
    except MapGPTError as error:
        raise SystemExit(f"{path}: {error}")
    set_threads(args.threads)
    spec = ModelRegistry.load().resolve_base(args.model, backend="transformers")
    loaded = []  # the base and its engine, loaded once an adapter has a state left to score

    def loader(adapter: Path | None):
        def load():
            if not loaded:
                base, engine = hf.load_for_training(spec)
                loaded[:] = [base.eval(), engine]
            base, engine = loaded
            return (hf.with_adapter(copy.deepcopy(base), adapter) if adapter is not None else base), engine
        return load

    results = []
    for name, adapter in args.adapter:
        if adapter is None and name != "base":
            raise SystemExit(f"--adapter {name!r}: give NAME=FILE (or base)")
        sha = file_digest(adapter) if adapter is not None and adapter.is_file() else None
        header = {"adapter": str(adapter) if adapter else None, "adapter_sha256": sha, "model": spec.name,
                  "rows": file_digest(path), "variant": args.variant}
        scored = margins(loader(adapter), rows, args.runs_dir / "openings" / f"{name}.jsonl", header,
                         progress=not args.quiet)
        free = free_running(rows, args.answers / f"{name}.jsonl", sha) if args.answers else None
        results.append((name, str(adapter or "no adapter"), scored, free))
    lines = ["# Which way each adapter leans where it could stop", "",
             f"- command: `python eval/stop_openings.py {shlex.join(sys.argv[1:])}`",
             f"- machine: {platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}",
             f"- written by code {describe(code_version())}",
             f"- date: {time.strftime('%Y-%m-%d', time.gmtime())}",
             *([f"- note: {args.note}"] if args.note else []), "",
             f"The {len(rows)} `{args.variant}` rows of `{path}` (sha256 {file_digest(path)[:12]}...) that offer "
             f"stop. Margin: log p(`{STOP_OPENING}`) - log p(`{MOVE_OPENING}`) after the answer's text before "
             "them, teacher-forced by the transformers backend (base "
             f"`{spec.name}`); it leans to stop where the margin is above 0. Free-running: the states tool's "
             "kept answer to the same prompt, its Thought's opening and its action apart (the action letter "
             "can part from the Thought). s/state: seconds a state's margin took where it was scored (blank "
             "where the kept margins do not say).", "", *table(results, expert_stops), ""]
    text = "\n".join(lines)
    if args.output:
        args.output.write_text(text + "\n")
        print(f"wrote {args.output}")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
