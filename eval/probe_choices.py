"""How much of the expert's choice can be read from what a prompt says: a linear probe.

    python eval/probe_choices.py --data DIR [DIR ...] [--words instruction,clause] [--variant map]
        [--epochs 1,3,10,30] [--output FILE]

A softmax over each state's action options, scored by a linear model of plain
features of the prompt text alone (the option's direction word crossed with the
instruction's words and the step, the words its observation shares with the
instruction, whether its place was visited, stop crossed with the step), trained on
a make-data folder's ``train.jsonl`` and scored on its ``heldout.jsonl`` (train
scans held out of training: never val-unseen). Beside it: a uniformly random pick,
and always the first option. If the probe sits near chance, the prompts carry
little of what the expert knows, and no model trained on them will choose much
better; if it sits well above the navigator, the navigator has more to learn.
Several folders of the same states (one make-data command with other ``--captions``)
compare what each observation source gives away; ``--words clause`` tells the probe
where in the instruction the expert is, which separates following the instruction's
progress from choosing the option that matches it.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapgpt_local.navigator.expert import next_clause  # noqa: E402
from mapgpt_local.navigator.make_data import read_rows  # noqa: E402
from navigator import prompt_options  # noqa: E402  (eval/navigator.py, beside this file)
from mapgpt_local.provenance import code_version, describe  # noqa: E402
from mapgpt_local.report import bootstrap_interval, resample_indices  # noqa: E402

BUCKETS = 1 << 18
DIRECTIONS = ("go up", "go down", "turn left", "turn right", "turn around", "go forward", "move back")
WORD = re.compile(r"[a-z]+")
WORDS = ("instruction", "clause")


def _prompt_parts(user: str) -> tuple[str, list[str], int, list[str]]:
    """(instruction, trajectory places, step, option texts) of a MapGPT prompt."""
    instruction = re.search(r"^Instruction: (.*)$", user, re.M)
    trajectory = re.search(r"^Trajectory: (.*)$", user, re.M)
    step = re.search(r"^Action options \(step (\d+)\):", user, re.M)
    if not (instruction and step):
        raise ValueError("not a MapGPT prompt (no Instruction or Action options line)")
    places = re.findall(r"Place (\d+)", trajectory.group(1)) if trajectory else []
    return instruction.group(1), places, int(step.group(1)), prompt_options(user)


def option_features(instruction: str, visited: list[str], step: int, option: str) -> list[str]:
    label_text = option.split(". ", 1)[1] if ". " in option else option
    words = set(WORD.findall(instruction.lower()))
    step_bucket = str(min(step, 4))
    if label_text.strip().lower() == "stop":
        return ["stop", f"stop|step{step_bucket}", *(f"stop|w:{w}" for w in words)]
    direction = next((d for d in DIRECTIONS if label_text.startswith(d)), "other")
    seen = WORD.findall(label_text.split(":", 1)[1].lower()) if ":" in label_text else []
    nothing = "nothing recognisable" in label_text
    place = re.search(r"Place (\d+)", label_text)
    shared = len(words & set(seen)) if not nothing else 0
    feats = [f"d:{direction}", f"d:{direction}|step{step_bucket}", f"shared:{min(shared, 3)}",
             f"nothing:{nothing}", f"visited:{bool(place and place.group(1) in visited)}"]
    feats += [f"d:{direction}|w:{w}" for w in words]
    feats += [f"d:{direction}|step{step_bucket}|w:{w}" for w in words]
    feats += [f"seen:{w}|w:{w}" for w in set(seen) & words]
    return feats


def _hash(feature: str) -> int:
    return int.from_bytes(hashlib.blake2b(feature.encode(), digest_size=8).digest(), "little") % BUCKETS


def states(rows: list[dict], names: dict[int, str] | None = None,
           words: str = "instruction") -> list[tuple[list[np.ndarray], int]]:
    """Each row as (one feature-index array per option, the expert's option); ``names``
    collects each index's feature. ``words`` ``clause`` crosses the options with the words
    of the clause the expert's Thought names next instead of the whole instruction's (the
    instruction's where its Thought names none: stops): the probe then knows where in the
    instruction the expert is, and only the choice of option is left to it."""
    out = []
    for row in rows:
        user = next(m["content"] for m in row["messages"] if m["role"] == "user")
        instruction, visited, step, options = _prompt_parts(user)
        if words == "clause":
            instruction = next_clause(row["target"]) or instruction
        letter = re.search(r"Action: ?([A-Z]+)\s*$", row["target"]) or re.search(r'"Action": "([A-Z]+)"', row["target"])
        labels = [o.split(".", 1)[0] for o in options]
        if letter is None or letter.group(1) not in labels:
            raise ValueError(f"row {row['id']}: its action letter is not one of its options")
        feats = []
        for o in options:
            hashed = {_hash(f): f for f in option_features(instruction, visited, step, o)}
            if names is not None:
                names.update(hashed)
            feats.append(np.array(sorted(hashed)))
        out.append((feats, labels.index(letter.group(1))))
    return out


def fit(train, epochs: int, lr: float = 0.5, seed: int = 0) -> np.ndarray:
    """Softmax regression over each state's options, by plain SGD in a seeded order
    (no penalty: few epochs keep it from fitting the training states by heart)."""
    w = np.zeros(BUCKETS)
    rng = np.random.default_rng(seed)
    for epoch in range(epochs):
        rate = lr / (1 + epoch / 10)
        for i in rng.permutation(len(train)):
            feats, gold = train[i]
            scores = np.array([w[f].sum() for f in feats])
            p = np.exp(scores - scores.max())
            p /= p.sum()
            for k, f in enumerate(feats):
                w[f] -= rate * (p[k] - (k == gold))
    return w


def accuracy(w: np.ndarray, data) -> tuple[float, float, float]:
    """(probe, uniformly random, always the first option) shares of expert choices."""
    right = sum(int(np.argmax([w[f].sum() for f in feats]) == gold) for feats, gold in data)
    chance = sum(1 / len(feats) for feats, _ in data)
    first = sum(gold == 0 for _, gold in data)
    return right / len(data), chance / len(data), first / len(data)


def interval(w: np.ndarray, data, samples: int = 2000, seed: int = 0) -> tuple[float, float]:
    hits = np.array([int(np.argmax([w[f].sum() for f in feats]) == gold) for feats, gold in data], float)
    return bootstrap_interval(hits, resample_indices(len(hits), samples, seed))


def _probe_rows(folder: Path, variant: str, word_sets: list[str], epoch_counts: list[int],
                names: dict[int, str]):
    """The table rows of one folder, each word set's probes on its rows read once, the
    held-out states' counts, and the first word set's last probe's weights."""
    train_rows = [r for r in read_rows(folder / "train.jsonl") if r["variant"] == variant]
    held_rows = [r for r in read_rows(folder / "heldout.jsonl") if r["variant"] == variant]
    if not train_rows or not held_rows:
        sys.exit(f"{folder}: no {variant} rows in train.jsonl or heldout.jsonl")
    moves = [o for r in held_rows for o in _prompt_parts(next(m["content"] for m in r["messages"]
                                                            if m["role"] == "user"))[3] if ":" in o]
    blind = sum("<nothing recognisable>" in o for o in moves)
    rows, first_weights = [], None
    for words in word_sets:
        train, held = states(train_rows, names, words), states(held_rows, words=words)
        for epochs in epoch_counts:
            w = fit(train, epochs)
            probe, chance, first = accuracy(w, held)
            low, high = interval(w, held)
            rows.append(f"| `{folder}` | {words} | {100 * blind / len(moves):.0f} | {epochs} | "
                        f"{100 * accuracy(w, train)[0]:.1f} | {100 * probe:.1f} [{100 * low:.1f}, {100 * high:.1f}] |")
        first_weights = w if first_weights is None else first_weights
    return rows, (len(train), len(held), chance, first), first_weights


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, nargs="+", metavar="DIR",
                        help="make-data folders (train.jsonl, heldout.jsonl) of the same states, a probe each")
    parser.add_argument("--variant", default="map")
    parser.add_argument("--epochs", default="1,3,10,30", help="a probe per count of training epochs (comma-joined)")
    parser.add_argument("--words", default="instruction",
                        help="the words crossed with each option, comma-joined: instruction (the whole "
                             "instruction's), clause (those of the clause the expert's Thought names next: the "
                             "expert's progress given to the probe, the instruction's where it names none)")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    word_sets = args.words.split(",")
    for words in word_sets:
        if words not in WORDS:
            parser.error(f"--words: {words!r} is not one of {', '.join(WORDS)}")
    epoch_counts = [int(e) for e in args.epochs.split(",")]
    started = time.time()
    names: dict[int, str] = {}
    rows, counts, first_weights = [], {}, None
    for folder in args.data:
        folder_rows, counts[folder], w = _probe_rows(folder, args.variant, word_sets, epoch_counts, names)
        rows += folder_rows
        first_weights = w if first_weights is None else first_weights
    n_train, n_held, chance, first = counts[args.data[0]]
    differ = [str(f) for f, c in counts.items() if c != counts[args.data[0]]]
    if differ:
        sys.exit(f"{', '.join(differ)}: other states than {args.data[0]} (the counts of training or held-out "
                 "states, or the held-out states' options or labels, differ): a table compares probes on the "
                 "same states")
    lines = ["# How much of the expert's choice the prompt text gives away (a linear probe)", "",
             f"- command: `python eval/probe_choices.py {' '.join(sys.argv[1:])}`",
             f"- machine: {platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}",
             f"- code: {describe(code_version())}; date: {time.strftime('%Y-%m-%d', time.gmtime(started))}",
             f"- variant {args.variant}: {n_train} training states, {n_held} held-out states (train scans held "
             f"out of training) in every folder", "",
             "| data | words crossed with the options | held-out move options `<nothing recognisable>` % | "
             "epochs | on its own training states % | expert's choice on held-out states % [95%] |",
             "|---|---|---|---|---|---|", *rows, "",
             f"Uniformly random: {100 * chance:.1f}% (expected); always the first option: {100 * first:.1f}%. "
             "Words: `instruction`, the whole instruction's; `clause`, those of the clause the expert's Thought "
             "names next (the instruction's where it names none), so the probe is told where in the "
             "instruction the expert is and only the choice of option is left to it.", "",
             f"The heaviest features of the first folder's last probe ({word_sets[0]} words; weight, feature; `d:` "
             "the option's direction, `w:` a word, `stepN` the step):", "",
             *(f"- {first_weights[k]:+.2f} `{names.get(k, k)}`" for k in np.argsort(-np.abs(first_weights))[:12]),
             ""]
    text = "\n".join(lines)
    if args.output:
        args.output.write_text(text)
        print(f"wrote {args.output}")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
