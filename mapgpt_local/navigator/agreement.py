"""How often a run's decisions were the expert's.

SR moves in steps of 2 points on 50 episodes; a run's ~500 decisions say more about a
policy: each is scored against the expert in the state the run was really in (its
own episode logs), beside what a uniformly random pick among the same options would
score there. A policy that reads nothing from its prompt sits at the chance figure.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..data import load_episodes
from ..rundir import read_config, run_data
from ..errors import DataError
from ..llm.base import OfferedOption
from ..sim.graph import NavGraph
from .expert import shortest_options


@dataclass(frozen=True)
class EpisodeChoices:
    instr_id: str
    decisions: int
    expert: int  # decisions whose option is as short to the goal as the expert's
    by_chance: float  # what a uniformly random pick among the same options gets on average


def expert_labels(graph: NavGraph, goal: str, here: str, options: Sequence[OfferedOption]) -> frozenset[str]:
    """The labels as good as the expert's (ties are all right)."""
    return frozenset(o.label for o in shortest_options(graph, here, goal, options))


def run_choices(run_dir: Path) -> list[EpisodeChoices]:
    """Every finished episode of a run (``preds.jsonl`` order) scored decision by
    decision; empty for an agent that logs no decisions (random)."""
    run_dir = Path(run_dir)
    if not (run_dir / "episodes").is_dir():
        return []
    config = read_config(run_dir)
    data = run_data(run_dir)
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
        for step in steps:
            options = [OfferedOption(o["label"], o["kind"], o["text"], o.get("place"), o.get("viewpoint"))
                       for o in step["options"]]
            right = expert_labels(graph, goal, step["viewpoint"], options)
            expert += step["action"]["label"] in right
            chance += len(right) / len(options)
        out.append(EpisodeChoices(pred["instr_id"], len(steps), expert, chance))
    return out
