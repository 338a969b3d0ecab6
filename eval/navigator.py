"""The trained navigator: its learning curve on held-out train scans, and val-unseen.

    python eval/navigator.py curve --train DIR [--episodes 50] [--paired-with RUN ...] [--output FILE] [-- RUN FLAGS]
    python eval/navigator.py compare --map-adapter A.gguf [--nomap-adapter B.gguf] [--sample 216]
                                     [--tasks r2r,reverie] [--only ROWS] [--no-run] [--output FILE] [-- RUN FLAGS]
    python eval/navigator.py states --data DIR --adapter NAME=A.gguf [NAME=B.gguf ...] [--rows N]
                                    [--adapter-flags NAME=FLAGS ...] [--adapter-data NAME=DIR ...]
                                    [--output FILE] [-- RUN FLAGS]
    python eval/navigator.py training --training NAME=DIR [NAME=DIR ...] [--up-to N] [--output FILE]
    python eval/navigator.py runs --run NAME=DIR [NAME=DIR ...] [--title T] [--output FILE]

``curve``: every snapshot of a training run (``DIR/snapshots/step-N``) exported to a
LoRA GGUF and run on ``--episodes`` seeded episodes of the training data's held-out
train scans (never val-unseen: no data size or checkpoint is chosen by its score),
with its validation loss beside it. ``compare``: R2R val-unseen (and REVERIE
val-unseen, zero-shot transfer) with the base model, the trained model with the map,
the no-map adapter on ``--no-map`` prompts, the trained model without the grammar,
and the rule and random baselines, through ``mapgpt-local report`` (95% intervals,
paired differences to the first row), then each question the table asks (does the
map help, does training, is the grammar still needed, the navigator against the rule
and a random walk) as the paired difference of its two rows on the episodes both
finished. ``states``: each adapter (``base`` for none)
answers the prompts of a make-data folder's held-out rows (train scans, the expert's
own states, byte for byte the run's prompts) under the run's constraint, and is
scored on whether its action is the expert's label: the same states for every
adapter, so differences are paired (``--adapter-data``: an adapter trained on another
make-data folder's prompts of the same states, its plans written otherwise, say, answers
that folder's). ``training``: training runs side by side (the
settings that differ, seconds per step, samples an hour, the loss, the held-out
validation loss at common checkpoints), e.g. float32 against bfloat16 autocast.
``runs``: finished runs (a DAgger round's adapter against the navigator on held-out
train scans, say) through ``report``, with each one's share of expert decisions.
Runs are kept under ``--runs-dir`` and resumed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapgpt_local.errors import MapGPTError  # noqa: E402
from mapgpt_local.llm.base import stop_label  # noqa: E402
from mapgpt_local.navigator.agreement import named_share, run_choices, thought_labels  # noqa: E402
from mapgpt_local.navigator.expert import next_clause  # noqa: E402
from mapgpt_local.navigator.row_options import prompt_offered, prompt_options, row_offered  # noqa: E402,F401 (eval scripts import them from here)
from mapgpt_local.navigator.settings import data_files, recorded_settings  # noqa: E402
from mapgpt_local.provenance import code_version, describe  # noqa: E402
from mapgpt_local.report import (DIFFERENCE_HEADER, DIFFERENCE_KEYS, bootstrap_interval, build_report,  # noqa: E402
                                 difference_cell, render_markdown, resample_indices)
from mapgpt_local.rundir import PREDS, has_episodes  # noqa: E402


def named_path(item: str) -> tuple[str, Path | None]:
    """``NAME=PATH`` as (NAME, PATH); a bare ``NAME`` as (NAME, None): the caller says
    what a bare name means (a path named by itself, or ``states``' ``base``)."""
    name, sep, path = item.partition("=")
    if not name or (sep and not path):
        raise argparse.ArgumentTypeError(f"{item!r}: give NAME=PATH")
    return name, Path(path) if sep else None


def named_flags(item: str) -> tuple[str, list[str]]:
    """``NAME=FLAGS`` as (NAME, the run flags FLAGS spells, split as a shell would)."""
    name, sep, flags = item.partition("=")
    if not name or not sep or not flags.strip():
        raise argparse.ArgumentTypeError(f"{item!r}: give NAME=FLAGS, e.g. 'cont20=--stop-bias 0.5'")
    return name, shlex.split(flags)


def adapter_run_flags(name: str, path: Path | None, shared: list[str], own: dict[str, list[str]]) -> list[str]:
    """The run flags ``states`` answers one adapter's rows with: the shared ones after
    ``--``, that adapter's own (``--adapter-flags``), then its ``--lora``."""
    flags = [*shared, *own.get(name, [])]
    return [*flags, *(["--lora", str(path)] if path else base_model(flags))]


def base_model(run_flags: list[str]) -> list[str]:
    """Flags for the model without the navigator's adapter: the run flags' own
    ``--model``, else the registry's base (its default model carries the adapter)."""
    if "--model" in run_flags:
        return []
    from mapgpt_local.llm.registry import ModelRegistry

    return ["--model", ModelRegistry.load().bases["llama-cpp"]]


def run(args: list[str], run_dir: Path) -> dict:
    """The run's metrics, with ``code``: the code that started it."""
    command = [sys.executable, "-m", "mapgpt_local", "run", *args, "--output", str(run_dir)]
    print(f"{run_dir.name}: {shlex.join(command[3:])}", flush=True)
    # the run's progress bar and messages go to this script's stderr: a val-unseen row takes hours
    done = subprocess.run(command, cwd=ROOT, stdout=subprocess.DEVNULL)
    if done.returncode != 0:
        sys.exit(f"run failed ({run_dir}, exit {done.returncode}): its messages are above")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    metrics["code"] = describe(json.loads((run_dir / "config.json").read_text()).get("code"))
    return metrics


THOUGHT_MOVE_WORDS = "`So I ... to Place N`, without the map `So I <the option>`, as the expert's answers do"
CHOICE_COLUMNS = ("expert's choice % [95%] | by chance % | Thought's move taken % | "
                  "Thought's move the expert's % (by chance)")
CHOICE_WORDS = (f"how often a Thought that names its move ({THOUGHT_MOVE_WORDS}) is followed by that "
                "action, and how often the move it names is the expert's choice (what an action tied to the "
                "Thought would have scored in the same states; where its words fit several options, as "
                "neighbours in one view read alike without the map, the share of them that are; beside a "
                "uniformly random move among the moves offered in those states)")


def choice_cells(choices: list, samples: int = 2000, seed: int = 0) -> str:
    """The share of decisions that were the expert's with its 95% interval over the
    episodes of ``choices`` (``run_choices``), the chance figure in the same states, and
    of decisions whose Thought named a move, the share the action then took and the
    share that named the expert's choice (four table cells)."""
    import numpy as np

    if not choices:
        return " | | | "
    r = np.array([c.expert for c in choices], float)
    m = np.array([c.decisions for c in choices], float)
    chance = sum(c.by_chance for c in choices) / m.sum()
    idx = resample_indices(len(m), samples, seed)
    low, high = np.percentile(100 * r[idx].sum(1) / np.maximum(m[idx].sum(1), 1), [2.5, 97.5])
    named = sum(c.thought_moves for c in choices)
    acted = f"{100 * sum(c.acted_on_thought for c in choices) / named:.1f} (of {named})" if named else "–"
    right = (f"{100 * sum(c.thought_expert for c in choices) / named:.1f} "
             f"({100 * sum(c.thought_by_chance for c in choices) / named:.1f})") if named else "–"
    return f"{100 * r.sum() / m.sum():.1f} [{low:.1f}, {high:.1f}] | {100 * chance:.1f} | {acted} | {right}"


def heldout_states(data: Path, variant: str, rows: int | None) -> list[dict]:
    """The held-out rows of ``variant``, the first ``rows`` in a seeded order fixed by
    their ids (so any count is a prefix of a larger one)."""
    import hashlib

    from mapgpt_local.navigator.make_data import read_rows

    held = [r for r in read_rows(data / "heldout.jsonl") if r["variant"] == variant]
    if not held:
        sys.exit(f"{data}/heldout.jsonl holds no {variant} rows (make-data --holdout-scans K)")
    held.sort(key=lambda r: hashlib.sha256(r["id"].encode()).hexdigest())
    return held[:rows] if rows else held


def _option_labels(user: str) -> list[str]:
    return [o.label for o in prompt_offered(user)]


def thought_figures(rows: list[dict], answers: list[dict]) -> dict[str, list[float]]:
    """One value per state: ``names`` (1 where the answer's Thought names its move as the
    expert's texts do, ``thought_labels``), ``right`` (the share of the named move that is
    the expert's option) and ``agree`` (1 where the letter is the named move's); the
    last two are 0 where nothing is named."""
    figures = {"names": [], "right": [], "agree": []}
    for row, answer in zip(rows, answers):
        said = thought_labels(answer["text"], row_offered(row))
        figures["names"].append(float(said is not None))
        figures["right"].append(0.0 if said is None else float(named_share(said, frozenset({answer["expert"]}))))
        figures["agree"].append(float(said is not None and answer["chosen"] in said))
    return figures


def clause_figures(rows: list[dict], answers: list[dict]) -> dict[str, list[float]]:
    """One value per state: ``moves`` (1 where the expert's label names the clause that
    comes next, ``Next: '...'``, before a move), ``same`` (1 there where the answer's
    Thought names the same clause), ``same_right`` and ``other_right`` (1 where the
    answer's action is the expert's, among the states of ``same`` and of the rest of
    ``moves``); ``other`` is ``moves`` less ``same``."""
    figures = {"moves": [], "same": [], "other": [], "same_right": [], "other_right": []}
    for row, answer in zip(rows, answers):
        expert = next_clause(row["target"])
        moves = expert is not None
        same = moves and next_clause(answer["text"]) == expert
        right = answer["chosen"] == answer["expert"]
        for key, value in (("moves", moves), ("same", same), ("other", moves and not same),
                           ("same_right", same and right), ("other_right", moves and not same and right)):
            figures[key].append(float(value))
    return figures


def ratio_cells(part, whole, idx, reference=None) -> tuple[str, str]:
    """Table cells of ``sum(part) / sum(whole)`` over states (a share among the states
    ``whole`` counts) in % with a 95% interval over the state resamples ``idx``, and
    its difference to ``reference`` (a ``(part, whole)`` of the same states; empty
    without one), resampled together so the two are paired by state."""
    import numpy as np

    def shares(p, w):
        with np.errstate(invalid="ignore", divide="ignore"):
            return 100 * p[idx].sum(axis=1) / w[idx].sum(axis=1)

    if whole.sum() == 0:
        return "", ""
    point = 100 * part.sum() / whole.sum()
    resampled = shares(part, whole)
    low, high = np.nanpercentile(resampled, [2.5, 97.5])
    cell = f"{point:.1f}% [{low:.1f}, {high:.1f}]"
    if reference is None or reference[1].sum() == 0:
        return cell, ""
    dl, dh = np.nanpercentile(resampled - shares(*reference), [2.5, 97.5])
    return cell, f"{point - 100 * reference[0].sum() / reference[1].sum():+.1f} [{dl:+.1f}, {dh:+.1f}]"


def stop_figures(rows: list[dict], answers: list[dict]) -> dict:
    """The answers split by what the expert did: of the states where it stops, how
    many the answer stops at; how often the answer stops where it moves; and, on the
    states where it moves, which answers were its choice (one 0/1 per such state)."""
    expert_stops = stopped_there = stopped_early = 0
    on_moves = []
    for row, answer in zip(rows, answers):
        stop = stop_label(row_offered(row))
        if stop is not None and answer["expert"] == stop:
            expert_stops += 1
            stopped_there += answer["chosen"] == stop
        else:
            stopped_early += stop is not None and answer["chosen"] == stop
            on_moves.append(float(answer["chosen"] == answer["expert"]))
    return {"expert_stops": expert_stops, "stopped_there": stopped_there, "stopped_early": stopped_early,
            "on_moves": on_moves}


def share_cells(hits, reference, idx) -> tuple[str, str]:
    """Table cells of a 0/1 array: its share in % with a 95% interval over the
    resamples ``idx``, and its paired difference to ``reference`` (empty without one)."""
    low, high = (100 * v for v in bootstrap_interval(hits, idx))
    share = f"{100 * hits.mean():.1f} [{low:.1f}, {high:.1f}]"
    if reference is None:
        return share, ""
    d = hits - reference
    dl, dh = (100 * v for v in bootstrap_interval(d, idx))
    return share, f"{100 * d.mean():+.1f} [{dl:+.1f}, {dh:+.1f}]"


def kept_records(out: Path, header: dict, refusal: str) -> dict[str, dict]:
    """The JSON records kept in ``out`` by their ``id``, under its first line ``header``
    (a new file is begun with it); a file begun under another header is refused,
    ``refusal`` saying what it holds."""
    if out.is_file():
        lines = out.read_text().splitlines()
        if not lines or json.loads(lines[0]) != header:
            sys.exit(f"{out} {refusal}: remove it or use another --runs-dir")
        return {d["id"]: d for d in map(json.loads, lines[1:])}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(header) + "\n")
    return {}


def same_states(rows: list[dict], other: list[dict], folder: Path) -> None:
    """Exit naming ``folder`` and the first row where ``other`` (another make-data folder's
    held-out rows) is not the states of ``rows``: the same ids, options and expert's action."""
    from mapgpt_local.mapgpt.parse import parse_answer

    if [r["id"] for r in other] != [r["id"] for r in rows]:
        sys.exit(f"{folder}/heldout.jsonl holds other states than --data's ({len(other)} rows against {len(rows)})")
    for a, b in zip(rows, other):
        labels = list(a["labels"])
        if a["labels"] != b["labels"] or (parse_answer(a["target"], labels).action
                                          != parse_answer(b["target"], labels).action):
            sys.exit(f"{folder}/heldout.jsonl row {b['id']}: other options or another expert's action than --data's")


def answer_states(rows: list[dict], run_flags: list[str], out: Path, data: Path | None = None) -> list[dict]:
    """Each row's prompt answered as ``run`` with ``run_flags`` would answer it, one
    JSON line per row in ``out`` (resumed; a file of other flags is refused). ``data``:
    the make-data folder the rows come from, named in the file's header where it is not
    the table's own, so answers to one folder's prompts are never taken for another's."""
    from tqdm import tqdm

    from mapgpt_local.cli import build_parser
    from mapgpt_local.data import DataDir, demo_data_dir
    from mapgpt_local.factory import build_agent
    from mapgpt_local.identity import file_digest
    from mapgpt_local.llm.base import CompletionRequest
    from mapgpt_local.mapgpt.parse import parse_answer

    args = build_parser().parse_args(["run", *run_flags])
    header = {"run_flags": run_flags, "lora_sha256": file_digest(Path(args.lora)) if args.lora else None}
    if data is not None:
        header["data"] = str(data)
    done = kept_records(out, header, "holds answers of other run flags, another adapter or other prompts")
    todo = [r for r in rows if r["id"] not in done]
    if todo:
        # the prompts are the rows' own: the agent gives the backend and the constraint's bounds, its
        # observer (of whatever data directory) is never asked
        agent, _ = build_agent(args, DataDir(demo_data_dir()))
        c = agent.config
        with out.open("a") as sink:
            for row in tqdm(todo, desc=out.stem, unit="state"):
                roles = {m["role"]: m["content"] for m in row["messages"]}
                labels = _option_labels(roles["user"])
                constraint = None
                if c.constrained:
                    constraint = c.answer_constraint(labels)
                request = CompletionRequest(system=roles.get("system", ""), user=roles["user"], constraint=constraint,
                                            max_tokens=c.max_tokens, temperature=c.temperature,
                                            seed=c.seed + row["step"],
                                            stop_label=stop_label(row_offered(row)))
                got = agent.backend.complete(request)
                chosen = parse_answer(got.text, labels, c.prompt.response_format).action
                expert = parse_answer(row["target"], labels, c.prompt.response_format).action
                record = {"id": row["id"], "options": len(labels), "expert": expert, "chosen": chosen,
                          "seconds": round(got.seconds, 3), "text": got.text}
                sink.write(json.dumps(record) + "\n")
                sink.flush()
                done[row["id"]] = record
    return [done[r["id"]] for r in rows]


def states(args) -> list[str]:
    import numpy as np

    rows = heldout_states(args.data, args.variant, args.rows)
    named = []
    for name, path in args.adapter:
        if path is None and name != "base":
            sys.exit(f"--adapter {name!r}: give NAME=FILE.gguf (or base)")
        named.append((name, path))
    own = dict(args.adapter_flags)
    unknown = set(own) - {name for name, _ in named}
    if unknown:
        sys.exit(f"--adapter-flags names no --adapter: {', '.join(sorted(unknown))}")
    own_data = {}
    for name, folder in args.adapter_data:
        if name not in {n for n, _ in named} or folder is None:
            sys.exit(f"--adapter-data {name}: give NAME=FOLDER for a NAME of --adapter")
        own_data[name] = heldout_states(folder, args.variant, args.rows)
        same_states(rows, own_data[name], folder)
    folders = dict(args.adapter_data)
    results = {}
    for name, path in named:
        flags = adapter_run_flags(name, path, args.extra, own)
        results[name] = answer_states(own_data.get(name, rows), flags, args.runs_dir / "states" / f"{name}.jsonl",
                                      folders.get(name))
    idx = resample_indices(len(rows), 2000, 0)
    chance = 100 * np.mean([1 / r["options"] for r in results[named[0][0]]])
    first = np.array([r["chosen"] == r["expert"] for r in results[named[0][0]]], float)
    table = ["| adapter | expert's choice % [95%] | paired difference to the first [95%] | Thought names a place "
             "| ... the expert's [95%] | ... and the letter is its [95%] | paired difference to the first [95%] "
             "| s/decision |",
             "|---|---|---|---|---|---|---|---|"]
    thoughts = {name: {k: np.array(v) for k, v in thought_figures(rows, results[name]).items()} for name, _ in named}
    lead = thoughts[named[0][0]]
    for name, path in named:
        hits = np.array([r["chosen"] == r["expert"] for r in results[name]], float)
        is_first = name == named[0][0]
        share_cell, diff = share_cells(hits, None if is_first else first, idx)
        seconds = np.mean([r["seconds"] for r in results[name]])
        t = thoughts[name]
        right, _ = ratio_cells(t["right"], t["names"], idx)
        agree, agree_diff = ratio_cells(t["agree"], t["names"], idx,
                                        None if is_first else (lead["agree"], lead["names"]))
        flags = f", `{shlex.join(own[name])}`" if name in own else ""
        flags += f", the prompts of `{folders[name]}`" if name in folders else ""
        table.append(f"| {name} (`{path or 'no adapter'}`{flags}) | {share_cell} | {diff} | "
                     f"{100 * t['names'].mean():.0f}% | {right} | {agree} | {agree_diff} | {seconds:.2f} |")
    table.append(f"| uniformly random (expected) | {chance:.1f} | | | | | | |")
    split = {name: stop_figures(rows, results[name]) for name, _ in named}
    reference = np.array(split[named[0][0]]["on_moves"])
    move_idx = resample_indices(len(reference), 2000, 0)
    apart = ["| adapter | stopped at the expert's stops | stopped where the expert moves | expert's choice on "
             "its moves % [95%] | paired difference to the first [95%] |", "|---|---|---|---|---|"]
    for name, _ in named:
        f = split[name]
        hits = np.array(f["on_moves"])
        share_cell, diff = share_cells(hits, None if name == named[0][0] else reference, move_idx)
        apart.append(f"| {name} | {f['stopped_there']} of {f['expert_stops']} | {f['stopped_early']} of "
                     f"{len(hits)} | {share_cell} | {diff} |")
    clauses = {name: {k: np.array(v) for k, v in clause_figures(rows, results[name]).items()} for name, _ in named}
    progress = ["| adapter | its Thought's next clause the expert's [95%] | expert's choice where it is [95%] | "
                "... where it is not [95%] |", "|---|---|---|---|"]
    for name, _ in named:
        c = clauses[name]
        same, _ = ratio_cells(c["same"], c["moves"], idx)
        same_right, _ = ratio_cells(c["same_right"], c["same"], idx)
        other_right, _ = ratio_cells(c["other_right"], c["other"], idx)
        progress.append(f"| {name} | {same} | {same_right} | {other_right} |")
    n_clause = int(clauses[named[0][0]]["moves"].sum())
    return [f"{len(rows)} held-out `{args.variant}` states of `{args.data}` (train scans held out of training, "
            f"the expert's own states), each answered once under the run's constraint; run flags "
            f"`{shlex.join(args.extra)}` (an adapter's own after its file). Expert's choice: the answer's action is the row's label. The "
            f"Thought columns read the answer's Thought where it names its move ({THOUGHT_MOVE_WORDS}): how "
            "often it does, how often that move is the expert's, and how often the action letter is that "
            "move's (the model acting on what it wrote), the last two among the answers that name one, their "
            "intervals over resamples of the states (each adapter's share among its own naming answers in "
            "the same resample, so the difference is paired by state).", "", *table, "",
            "The same answers apart by what the expert does: stop (where it stops, and where the answer "
            "stops instead of moving) or move (the expert's choice on the states where it moves; intervals "
            "over those states):", "", *apart, "",
            f"Following the instruction apart from choosing the option: at the {n_clause} states where the "
            "expert's label names the clause that comes next before a move (`Next: '...'`), how often the "
            "answer's Thought names the same clause, and the expert's choice among those states and among the "
            "rest (intervals over resamples of all the states):", "", *progress, ""]


def export(snapshot: Path) -> Path:
    out = snapshot / "adapter.gguf"
    if not out.is_file():
        subprocess.run([sys.executable, "-m", "mapgpt_local", "export-lora", str(snapshot), "--output", str(out)],
                       cwd=ROOT, check=True, capture_output=True)
    return out


def head(title: str, started: float, note: str | None) -> list[str]:
    return [f"# {title}", "",
            f"- command: `python eval/navigator.py {shlex.join(sys.argv[1:])}`",
            f"- machine: {platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}; no GPU",
            f"- written by code {describe(code_version())}"
            + ("; the code column says which code ran each row" if sys.argv[1:2] != ["states"] else ""),
            f"- date: {time.strftime('%Y-%m-%d', time.gmtime(started))}",
            *([f"- note: {note}"] if note else []), ""]


def curve(args) -> list[str]:
    train_dir = args.train
    settings = recorded_settings(train_dir)
    data_dir = data_files(settings)[0].parent  # its held-out rows validated the training
    summary = json.loads((data_dir / "summary.json").read_text())
    held = summary["holdout_scans"]
    if not held:
        sys.exit(f"{data_dir} has no held-out scans (make-data --holdout-scans K)")
    history = {}
    source = train_dir / "checkpoint" / "history.json"
    if source.is_file():
        history = {v["step"]: v for v in json.loads(source.read_text())["validation"]}
    snapshots = sorted((train_dir / "snapshots").glob("step-*"))
    if args.steps:
        wanted = {int(s) for s in args.steps.split(",")}
        snapshots = [s for s in snapshots if int(s.name.split("-")[1]) in wanted]
    select = ["--dataset", "r2r", "--data-dir", str(args.data_dir), "--split", "train", "--scans", ",".join(held),
              "--sample", str(args.episodes), "--seed", "0", *args.extra]
    rows = [f"| step | training samples | SR | OSR | SPL | NE | {CHOICE_COLUMNS} "
            "| validation loss | choice-token loss | letter right (teacher-forced) | s/step | code |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def cells(m: dict, run_dir: Path) -> str:
        return f"{m['sr']:.1f} | {m['osr']:.1f} | {m['spl']:.1f} | {m['ne']:.2f} | {choice_cells(run_choices(run_dir, args.runs_data_dir))}"

    def fmt(value, digits=3):
        return "" if value is None else f"{value:.{digits}f}"

    dirs = []
    if not args.no_base:
        dirs.append(args.runs_dir / "curve" / "step-00000")
        base = run([*select, *base_model(select)], dirs[-1])
        rows.append(f"| 0 (base model) | 0 | {cells(base, dirs[-1])} | | | | "
                    f"{base.get('seconds_per_step', 0):.2f} | {base['code']} |")
    for label, flags in (("rule (word overlap)", ["--backend", "rule"]), ("random", ["--agent", "random"])):
        out = args.runs_dir / "curve" / label.split(" ")[0]
        m = run([*select[:select.index("--seed") + 2], *flags], out)  # the model's flags are not theirs
        rows.append(f"| {label} | | {cells(m, out)} | | | | | {m['code']} |")
    for snap in snapshots:
        step = int(snap.name.split("-")[1])
        dirs.append(args.runs_dir / "curve" / snap.name)
        m = run([*select, "--lora", str(export(snap))], dirs[-1])
        val = history.get(step, {})
        letters = val.get("action_accuracy")
        rows.append(f"| {step} | {step * settings['batch']} | {cells(m, dirs[-1])} | {fmt(val.get('loss'))} | "
                    f"{fmt(val.get('decision_loss'))} | {'' if letters is None else f'{100 * letters:.0f}%'} | "
                    f"{m.get('seconds_per_step', 0):.2f} | {m['code']} |")
    trained = json.loads((train_dir / "checkpoint" / "history.json").read_text()) \
        if (train_dir / "checkpoint" / "history.json").is_file() else {"steps": [], "seconds": 0, "pieces": 0}
    cost = (f"Training so far: {len(trained['steps'])} of {settings['steps']} steps in {trained['pieces']} piece(s), "
            f"{trained['seconds'] / 3600:.2f} h of wall time at the last checkpoint "
            f"({3600 * len(trained['steps']) * settings['batch'] / max(trained['seconds'], 1):.0f} samples/h, "
            "validation included).")
    paired = []
    if args.paired_with:
        # earlier runs (another --episodes, another runs dir) beside these, on the episodes all of them finished
        report = build_report(sorted([*args.paired_with, *dirs], key=lambda d: d.name), samples=2000, seed=0)
        paired = [f"Paired with {', '.join(f'`{d}`' for d in args.paired_with)} (`mapgpt-local report` of these "
                  f"runs in step order, differences against the first):", "", render_markdown(report), ""]
    weight = settings.get("decision_weight", 1.0)
    answer_only = "" if settings.get("prompt_gradient", True) else ", gradient through the answer tokens only"
    answer_only += f", stop rows weighted {settings['stop_weight']:g}" if settings.get("stop_weight", 1.0) != 1.0 else ""
    return [cost, "", f"R2R train, {args.episodes} seeded episodes of the {len(held)} scans held out of training "
            f"({', '.join(held)}); training run `{train_dir}` ({settings['batch']} rows a step, lr {settings['lr']}, "
            f"rank {settings['rank']}, variant {settings['variant']}, decision weight {weight:g}{answer_only}).", "",
            "Expert's choice: the share of all decisions that took an option as short to the goal as the "
            "expert's (stop only at the goal), interval over episodes; by chance: what a uniformly random pick "
            "among the same options would get in the same states. Choice-token loss and letter right: on "
            "the validation rows, the loss at the chosen place's number and the action letter, and the share "
            "of rows whose action letter is the model's argmax given the expert's own text before it.", "",
            *rows, "", *paired]


def compare_grid(task: str, map_adapter: Path, nomap_adapter: Path | None,
                 run_flags: list[str] = ()) -> list[tuple[str, list[str]]]:
    """The rows of one task's table: (label, run flags)."""
    grid = [("base model (Gemma 3 270M)", base_model(list(run_flags))), ("trained, map", ["--lora", str(map_adapter)])]
    if nomap_adapter and task == "r2r":
        grid.append(("trained without the map (--no-map)", ["--no-map", "--lora", str(nomap_adapter)]))
    if task == "r2r":
        grid.append(("trained, map, no grammar", ["--no-grammar", "--lora", str(map_adapter)]))
    return grid + [("rule", ["--backend", "rule"]), ("random", ["--agent", "random"])]


def row_name(label: str) -> str:
    return label.split(" (")[0].replace(", ", "-").replace(" ", "-")


# the questions the table asks, each a paired difference (first row minus second)
QUESTIONS = [
    ("does the map help?", "trained-map", "trained-without-the-map"),
    ("does training help?", "trained-map", "base-model"),
    ("does it still need the grammar?", "trained-map-no-grammar", "trained-map"),
    ("the navigator against the rule", "trained-map", "rule"),
    ("the navigator against a random walk", "trained-map", "random"),
]


def question_rows(dirs: dict[str, Path], samples: int = 2000, seed: int = 0) -> list[str]:
    """One table line per question whose two rows both have runs: the paired
    difference on the episodes those two finished (often more than every row shares)."""
    lines = []
    for question, first, second in QUESTIONS:
        if first not in dirs or second not in dirs:
            continue
        report = build_report([dirs[second], dirs[first]], samples=samples, seed=seed)
        cells = " | ".join(difference_cell(report.rows[1], k) for k in DIFFERENCE_KEYS)
        lines.append(f"| {question} | {first} − {second} | {len(report.common)} | {cells} |")
    if not lines:
        return []
    return ["Each question on the episodes its two rows have both finished (paired per episode; 95% bootstrap "
            f"interval, {samples} resamples, seed {seed}; * when it excludes 0):", "",
            f"| question | difference | episodes | {DIFFERENCE_HEADER} |", "|---|---|---|" + "---|" * len(DIFFERENCE_KEYS),
            *lines, ""]


def compare(args) -> list[str]:
    sections = []
    for task in args.tasks.split(","):
        select = ["--dataset", task, "--data-dir", str(args.data_dir), "--split", "val_unseen",
                  "--sample", str(args.sample), "--seed", "0", *args.extra]
        grid = compare_grid(task, args.map_adapter, args.nomap_adapter, args.extra)
        chosen = [(label, flags) for label, flags in grid if args.only is None or row_name(label) in args.only]
        dirs, labels, unstarted = [], {}, []
        for label, flags in chosen:
            d = args.runs_dir / task / row_name(label)
            if args.no_run:
                if not has_episodes(d):
                    unstarted.append(label)
                    continue
            else:
                run([*select, *flags], d)
            dirs.append(d)
            labels[d.name] = label
        if unstarted:
            sections += [f"Not started yet under `{args.runs_dir / task}`: {'; '.join(unstarted)}.", ""]
        if not dirs:
            continue
        report = build_report(dirs, labels=[labels[d.name] for d in dirs], samples=2000, seed=0)
        sections += [f"## {task.upper()} val-unseen, {args.sample} seeded episodes", "", render_markdown(report), ""]
        common = set(report.common)
        agreement = []
        for row in report.rows:
            choices = [c for c in run_choices(Path(row["path"]), args.runs_data_dir) if c.instr_id in common]
            if choices:  # random logs no decisions
                agreement.append(f"| {row['run']} | {choice_cells(choices)} |")
        if agreement:
            sections += [f"Decisions that were the expert's on the same {len(report.common)} episodes (any option "
                         "as short to the annotated path's end, stop only there; interval over episodes), beside a uniformly "
                         f"random pick among the same options in the same states, and {CHOICE_WORDS}:", "",
                         f"| run | {CHOICE_COLUMNS} |", "|---|---|---|---|---|",
                         *agreement, ""]
        # a question is asked of every row with a run, in the table above (--only) or not
        with_runs = {row_name(label): args.runs_dir / task / row_name(label) for label, _ in grid
                     if has_episodes(args.runs_dir / task / row_name(label))}
        sections += question_rows({**with_runs, **{d.name: d for d in dirs}})
        missing = [label for label, _ in grid if label not in labels.values() and label not in unstarted]
        if missing:
            sections += [f"Not in the table above (`--only`): {'; '.join(missing)} (a question still asks of "
                         "any of them that has a run).", ""]
    return sections


def runs_side_by_side(args) -> list[str]:
    """Finished runs (``--run NAME=DIR``) through ``mapgpt-local report``, paired on the
    episodes all of them finished, and each one's share of expert decisions there."""
    runs = []  # (name, folder) in the order given: a folder named twice keeps both names
    for name, folder in args.run:
        folder = folder or Path(name)
        if not has_episodes(folder):
            sys.exit(f"{folder} holds no finished episodes ({PREDS})")
        runs.append((name, folder))
    report = build_report([folder for _, folder in runs], labels=[name for name, _ in runs], samples=2000, seed=0)
    common = set(report.common)
    agreement, unlogged = [], []
    for name, folder in runs:
        choices = [c for c in run_choices(folder, args.runs_data_dir) if c.instr_id in common]
        if choices:
            agreement.append(f"| {name} | {choice_cells(choices)} |")
        else:  # a random walk or the oracle keeps no step records
            unlogged.append(name)
    sections = [render_markdown(report), ""]
    if agreement:
        sections += [f"Decisions that were the expert's on the same {len(common)} episodes, beside a uniformly random "
                     f"pick among the same options in the same states, and {CHOICE_WORDS}:", "",
                     f"| run | {CHOICE_COLUMNS} |", "|---|---|---|---|---|", *agreement, ""]
    if unlogged:
        sections += [f"Not in the decisions table (no step records to score): {', '.join(unlogged)}.", ""]
    return sections


def trainings(args) -> list[str]:
    """Training runs side by side over their first ``--up-to`` steps: what differs in
    their settings, seconds per step and samples an hour, the training loss, and the
    held-out validation figures at the steps every run checkpointed."""
    runs = {}
    for name, folder in args.training:
        folder = folder or Path(name)
        history_file = folder / "checkpoint" / "history.json"
        if not history_file.is_file():
            sys.exit(f"{folder} holds no training checkpoint ({history_file})")
        settings = recorded_settings(folder)
        summary = folder / "train.json"
        code = json.loads(summary.read_text()).get("code") if summary.is_file() else None
        runs[name] = (settings, json.loads(history_file.read_text()), code)
    last = min(max((h["step"] for h in hist["steps"]), default=0) for _, hist, _ in runs.values())
    up_to = min(args.up_to or last, last)
    if up_to < 1:
        sys.exit("a run has no finished step")
    keys = sorted({k for settings, _, _ in runs.values() for k in settings})
    differ = [k for k in keys if len({json.dumps(s.get(k)) for s, _, _ in runs.values()}) > 1
              and k not in ("data", "data_sha256", "steps")]
    rows = []
    for name, (settings, hist, code) in runs.items():
        steps = [h for h in hist["steps"] if h["step"] <= up_to]
        seconds = sum(h["seconds"] for h in steps)
        losses = [h["loss"] for h in steps]
        tail = losses[-min(15, len(losses)):]
        rows.append(f"| {name} | {', '.join(f'{k} {settings.get(k)}' for k in differ) or '-'} | {len(steps)} | "
                    f"{seconds / len(steps):.1f} | {3600 * len(steps) * settings['batch'] / seconds:.0f} | "
                    f"{losses[0]:.3f} | {sum(tail) / len(tail):.3f} | {describe(code)} |")
    checked = sorted(set.intersection(*[{v["step"] for v in hist["validation"] if v["step"] <= up_to}
                                        for _, hist, _ in runs.values()]))
    names = list(runs)
    val = [f"| {step} | " + " | ".join(
        next(f"{v['loss']:.4f}" for v in runs[n][1]["validation"] if v["step"] == step) for n in names) + " |"
        for step in checked]
    return [f"Steps 1-{up_to} of each run (the same batches where the seed and batch size agree); code: the "
            "code of the run's last piece.", "",
            "| run | settings that differ | steps | s/step | samples/h | first loss | mean loss, last 15 steps | code |",
            "|---|---|---|---|---|---|---|---|", *rows, "",
            "Validation loss (answer tokens of the held-out rows) at the steps every run checkpointed:", "",
            "| step | " + " | ".join(names) + " |", "|---|" + "---|" * len(names), *val, ""]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=["curve", "compare", "states", "training", "runs"])
    parser.add_argument("--data-dir", type=Path, default=None,
                        help="the data the rows run on, and where the tables read the runs' data (default: "
                             "$MAPGPT_DATA, else ../shared/vln-data; the tables then find each run's own)")
    parser.add_argument("--train", type=Path, help="curve: the training run's folder")
    parser.add_argument("--steps", default=None, help="curve: only these snapshot steps (comma-joined)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--no-base", action="store_true", help="curve: leave out the base model's row")
    parser.add_argument("--paired-with", type=Path, nargs="+", default=[], metavar="RUN",
                        help="curve: earlier run directories to report beside these, paired on their common episodes")
    parser.add_argument("--data", type=Path, help="states: a make-data folder (its heldout.jsonl)")
    parser.add_argument("--variant", default="map", help="states: the rows' variant")
    parser.add_argument("--rows", type=int, default=None, help="states: the first N held-out rows (seeded order)")
    parser.add_argument("--adapter", nargs="+", type=named_path, default=[], metavar="NAME=FILE",
                        help="states: adapters to compare (base: none), the first is the reference")
    parser.add_argument("--adapter-flags", nargs="+", action="extend", type=named_flags, default=[],
                        metavar="NAME=FLAGS", help="states: run flags of one adapter's answers only, after the "
                                                   "shared ones (e.g. 'cont20-bias=--stop-bias 0.5')")
    parser.add_argument("--adapter-data", nargs="+", action="extend", type=named_path, default=[],
                        metavar="NAME=DIR", help="states: one adapter answers this make-data folder's held-out "
                                                 "prompts of the same states (ids, options and expert's actions "
                                                 "checked) instead of --data's")
    parser.add_argument("--map-adapter", type=Path)
    parser.add_argument("--nomap-adapter", type=Path)
    parser.add_argument("--sample", type=int, default=216)
    parser.add_argument("--tasks", default="r2r,reverie")
    parser.add_argument("--only", default=None,
                        help="compare: comma-joined rows to run and tabulate (default: all), e.g. "
                             "base-model,trained-map,trained-without-the-map,trained-map-no-grammar,rule,random")
    parser.add_argument("--no-run", action="store_true",
                        help="compare: run nothing, tabulate the rows' runs as they stand (a row still running "
                             "shows on the episodes every row has finished)")
    parser.add_argument("--training", nargs="+", action="extend", type=named_path, default=[], metavar="NAME=DIR",
                        help="training: training runs' folders to set side by side")
    parser.add_argument("--run", nargs="+", action="extend", type=named_path, default=[], metavar="NAME=DIR",
                        help="runs: run directories to report side by side, the first the reference")
    parser.add_argument("--up-to", type=int, default=None,
                        help="training: compare the first N steps (default: the fewest any run has)")
    parser.add_argument("--note", default=None)
    parser.add_argument("--title", default=None, help="runs: the page's title")
    parser.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "navigator")
    parser.add_argument("--output", type=Path, default=None)
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    args.extra = extra  # run flags after --
    # a data directory given is where every table reads its runs' data (checked against
    # their digests); left out, each run's is found from what it recorded
    args.runs_data_dir = args.data_dir
    args.data_dir = args.data_dir or Path(os.environ.get("MAPGPT_DATA", ROOT.parent / "shared" / "vln-data"))
    started = time.time()
    if args.mode == "curve":
        if not args.train:
            parser.error("curve needs --train DIR")
        body, title = curve(args), "The navigator's learning curve (held-out train scans)"
    elif args.mode == "runs":
        if not args.run:
            parser.error("runs needs --run NAME=DIR ...")
        body, title = runs_side_by_side(args), args.title or "Runs compared"
    elif args.mode == "training":
        if not args.training:
            parser.error("training needs --training NAME=DIR ...")
        body, title = trainings(args), "Training runs compared"
    elif args.mode == "states":
        if not (args.data and args.adapter):
            parser.error("states needs --data DIR and --adapter NAME=FILE ...")
        body, title = states(args), "The navigator's decisions in held-out expert states"
    else:
        if not args.map_adapter:
            parser.error("compare needs --map-adapter FILE")
        args.only = set(args.only.split(",")) if args.only else None
        known = {row_name(label) for task in ("r2r", "reverie") for label, _ in compare_grid(task, args.map_adapter, "x")}
        if args.only and args.only - known:
            parser.error(f"--only: unknown rows {', '.join(sorted(args.only - known))} (known: {', '.join(sorted(known))})")
        body, title = compare(args), "The trained navigator on val-unseen"
    text = "\n".join(head(title, started, args.note) + body)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text)
        print(f"wrote {args.output}")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except MapGPTError as exc:
        sys.exit(f"error: {exc}")
