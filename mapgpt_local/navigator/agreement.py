"""How often a run's decisions were the expert's.

SR moves in steps of 2 points on 50 episodes; a run's ~500 decisions say more about a
policy: each is scored against the expert in the state the run was really in (its
own episode logs), beside what a uniformly random pick among the same options would
score there. A policy that reads nothing from its prompt sits at the chance figure.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..data import load_episodes
from ..rundir import read_config, run_data
from ..errors import DataError
from ..llm.base import OfferedOption
from ..sim.graph import NavGraph
from .expert import plain_text, shortest_options


@dataclass(frozen=True)
class EpisodeChoices:
    instr_id: str
    decisions: int
    expert: int  # decisions whose option is as short to the goal as the expert's
    by_chance: float  # what a uniformly random pick among the same options gets on average
    thought_moves: int = 0  # decisions whose Thought names the move it makes (``thought_labels``)
    acted_on_thought: int = 0  # of those, decisions whose action is that move
    # of those, the decisions whose Thought names an option as short to the goal as the
    # expert's; a Thought whose words fit several options (without the map, neighbours in
    # one view read alike) scores the share of them that are
    thought_expert: float = 0.0
    thought_by_chance: float = 0.0  # of those, what a uniformly random move among the moves offered scores


# how the expert's Thought, and so a trained navigator's, names the move it decides on
_THOUGHT_MOVE = re.compile(r"So I [^.]*? to Place (\d+)")
_OPTION_PLACE = re.compile(r"\bPlace (\d+)")


def thought_move(answer: str) -> str | None:
    """The place number an answer's Thought says it moves to, if it says so."""
    found = _THOUGHT_MOVE.search(answer)
    return found.group(1) if found else None


def thought_labels(answer: str, options: Sequence[OfferedOption]) -> frozenset[str] | None:
    """The options an answer's Thought says it moves to, as the expert's texts name a
    move: ``So I ... to Place N`` with the map (the options to that place; none when
    the place is not offered), ``So I <the option's text>`` without it. None when the
    Thought names no move."""
    place = thought_move(answer)
    if place is not None:
        return frozenset(o.label for o in options if option_place(o.text) == place)
    named = frozenset(o.label for o in options if o.kind != "stop" and f"So I {plain_text(o.text)}" in answer)
    return named or None


def named_share(said: frozenset[str], right: frozenset[str]) -> float:
    """How much of a Thought's named move is right: the share of the options its words
    fit that are as good as the expert's (without the map, neighbours in one view read
    alike, and the words cannot tell them apart)."""
    return len(said & right) / len(said) if said else 0.0


def option_place(text: str) -> str | None:
    """The place number an option's text leads to (``turn left to Place 4: ...``)."""
    found = _OPTION_PLACE.search(text)
    return found.group(1) if found else None


def expert_labels(graph: NavGraph, goal: str, here: str, options: Sequence[OfferedOption]) -> frozenset[str]:
    """The labels as good as the expert's (ties are all right)."""
    return frozenset(o.label for o in shortest_options(graph, here, goal, options))


def run_choices(run_dir: Path, data_dir: Path | None = None) -> list[EpisodeChoices]:
    """Every finished episode of a run (``preds.jsonl`` order) scored decision by
    decision; empty for an agent that logs no decisions (random). ``data_dir``: where
    the run's data is on this machine (checked against the run's digests), when the
    path it recorded does not lead there."""
    run_dir = Path(run_dir)
    if not (run_dir / "episodes").is_dir():
        return []
    config = read_config(run_dir)
    data = run_data(run_dir, data_dir)
    goals = {e.id: e.goal for e in load_episodes(data, config["dataset"], config["split"])}
    out = []
    for line in (run_dir / "preds.jsonl").read_text().splitlines():
        pred = json.loads(line)
        record_path = run_dir / "episodes" / f"{pred['instr_id']}.json"
        if not record_path.is_file():
            raise DataError(f"{record_path}: the episode log of a finished episode is missing")
        if pred["instr_id"] not in goals:
            raise DataError(f"{run_dir}: episode {pred['instr_id']} is not in {config['dataset']} {config['split']}")
        graph, goal = data.graphs[pred["scan"]], goals[pred["instr_id"]]
        expert, chance, steps = 0, 0.0, json.loads(record_path.read_text())["steps"]
        named = acted = 0
        thought_right = thought_chance = 0.0
        for step in steps:
            options = [OfferedOption(o["label"], o["kind"], o["text"], o.get("place"), o.get("viewpoint"))
                       for o in step["options"]]
            right = expert_labels(graph, goal, step["viewpoint"], options)
            expert += step["action"]["label"] in right
            chance += len(right) / len(options)
            said = thought_labels(step.get("raw") or "", options)
            if said is not None:
                named += 1
                acted += step["action"]["label"] in said
                # what an action tied to the Thought would have scored in this same state
                thought_right += named_share(said, right)
                moves = [o.label for o in options if o.kind != "stop"]
                thought_chance += len(right.intersection(moves)) / len(moves) if moves else 0.0
        out.append(EpisodeChoices(pred["instr_id"], len(steps), expert, chance, named, acted, thought_right,
                                  thought_chance))
    return out
