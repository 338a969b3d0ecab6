"""Where make-data rows teach the stop: the rows that offer it, split by who took the
step that led there and by what the prompt's Previous Planning says comes next.

    python eval/stop_cues.py DIR [DIR ...] [--file train.jsonl] [--variant map] [--note TEXT] [--output FILE]

A navigator reads no distance to the goal: the prompt tells it it has arrived only
through what it sees and through its own Previous Planning, which the expert ends,
one move before the goal, with ``then 'stop at the destination'``. In the expert's
own states that plan is right about half the time it is offered; after a deliberate
detour, or after a student's move in a DAgger round (``make-data --student``), the
plan was the detour's or the student's, and the expert, who knows where the goal is,
moves on. Each line here counts, for one (step before, plan names the stop) pair,
the rows that offer stop and those the expert labels stop: a row set that teaches
"the plan says stop, yet move" more often than the expert's own states do teaches a
navigator to read its plan less, and it has little else that says "here".
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shlex
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapgpt_local.errors import MapGPTError  # noqa: E402
from mapgpt_local.identity import file_digest  # noqa: E402
from mapgpt_local.llm.base import stop_label  # noqa: E402
from mapgpt_local.navigator.expert import STOP_CLAUSE  # noqa: E402
from mapgpt_local.navigator.make_data import read_rows  # noqa: E402
from mapgpt_local.provenance import code_version, describe  # noqa: E402
from navigator import row_offered  # noqa: E402  (eval/navigator.py, beside this file)

STOP_NEXT = f"then '{STOP_CLAUSE}'"
FIRST_STEP = "(first step)"
ACTION = re.compile(r"^Action: ([A-Z])\s*$", re.M)


def previous_planning(user: str) -> str:
    """The text between ``Previous Planning:`` and ``Action options``."""
    found = re.search(r"^Previous Planning:\n(.*?)\n(?=Action options)", user, re.M | re.S)
    if found is None:
        raise ValueError("a prompt without its 'Previous Planning:' block before 'Action options'")
    return found.group(1).strip()


def plan_names_stop(user: str) -> bool:
    """Whether the prompt's Previous Planning says the stop comes after its move."""
    return previous_planning(user).rstrip(". ").endswith(STOP_NEXT)


def steps_before(rows: list[dict]) -> dict[str, str]:
    """Each row's id -> who acted in the state before it in its episode (the row
    one step earlier, same variant: its ``executed``), ``(first step)`` at step 0.
    A row whose earlier step is missing from ``rows`` is refused: its plan's author
    would be a guess."""
    by_step = {(r["episode"], r["variant"], r["step"]): r for r in rows}
    before = {}
    for row in rows:
        if row["step"] == 0:
            before[row["id"]] = FIRST_STEP
            continue
        earlier = by_step.get((row["episode"], row["variant"], row["step"] - 1))
        if earlier is None:
            raise MapGPTError(f"row {row['id']}: episode {row['episode']} has no {row['variant']} row at step "
                              f"{row['step'] - 1}, so who wrote its Previous Planning is unknown")
        before[row["id"]] = earlier["executed"]
    return before


def stop_cues(rows: list[dict]) -> dict[tuple[str, bool], tuple[int, int]]:
    """(step before, plan names the stop) -> (rows offering stop, of them labelled stop)."""
    before = steps_before(rows)
    offered, stopped = Counter(), Counter()
    for row in rows:
        user = next(m["content"] for m in row["messages"] if m["role"] == "user")
        stop = stop_label(row_offered(row))
        if stop is None:
            continue
        action = ACTION.search(row["target"])
        if action is None:
            raise MapGPTError(f"row {row['id']}: its target has no 'Action: <letter>' line")
        key = (before[row["id"]], plan_names_stop(user))
        offered[key] += 1
        stopped[key] += action.group(1) == stop
    return {key: (offered[key], stopped[key]) for key in sorted(offered)}


def render_table(name: str, cues: dict[tuple[str, bool], tuple[int, int]]) -> list[str]:
    lines = [f"{name}:", "",
             "| step before | plan names the stop | rows offering stop | labelled stop | % |",
             "|---|---|---|---|---|"]
    for (before, names), (offered, stopped) in cues.items():
        lines.append(f"| {before} | {'yes' if names else 'no'} | {offered} | {stopped} | {100 * stopped / offered:.0f} |")
    offered = sum(o for o, _ in cues.values())
    stopped = sum(s for _, s in cues.values())
    if offered:
        lines.append(f"| all | | {offered} | {stopped} | {100 * stopped / offered:.0f} |")
    return lines + [""]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="+", type=Path, help="make-data folders")
    parser.add_argument("--file", default="train.jsonl", help="which rows of each folder (train.jsonl, heldout.jsonl)")
    parser.add_argument("--variant", default="map", help="the rows' variant")
    parser.add_argument("--note", default=None, help="a line saying how the folders were made")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    lines = ["# Where the rows teach the stop", "",
             f"- command: `python eval/stop_cues.py {shlex.join(sys.argv[1:])}`",
             f"- machine: {platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}",
             f"- written by code {describe(code_version())}",
             f"- date: {time.strftime('%Y-%m-%d', time.gmtime())}",
             *([f"- note: {args.note}"] if args.note else []), "",
             f"Rows of each folder's `{args.file}` ({args.variant}) that offer stop. Step before: who acted "
             "in the state before (the expert, a deliberate detour, the student of a DAgger round), so whose "
             f"plan the prompt carries; plan names the stop: its Previous Planning ends `{STOP_NEXT}`.", ""]
    for folder in args.data:
        path = folder / args.file
        if not path.is_file():
            raise SystemExit(f"{path}: no such file (a make-data folder holds train.jsonl and heldout.jsonl)")
        rows = [r for r in read_rows(path) if r["variant"] == args.variant]
        if not rows:
            raise SystemExit(f"{path} holds no {args.variant} rows")
        try:
            lines += render_table(f"`{folder}` (sha256 {file_digest(path)[:12]}...)", stop_cues(rows))
        except MapGPTError as error:
            raise SystemExit(f"{path}: {error}")
    text = "\n".join(lines)
    if args.output:
        args.output.write_text(text + "\n")
        print(f"wrote {args.output}")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
