"""Training data from the simulator: every state an episode visits, its prompt as
``run`` renders it and the expert's answer, in one or more prompt variants.

The main variant decides where the episode goes (its teacher executes the
expert's answer, a detour or a student's); the other variants (``no-map``,
``no-planning``) are rendered in the same states by replaying its actions, so the
ablations train on the same states.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import random
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..data.episodes import Episode
from ..errors import MapGPTError
from ..mapgpt.agent import MapGPTAgent
from ..mapgpt.prompt import PromptSettings
from ..sim.env import NavEnv, Route, Stop
from .teacher import STOP, TeacherBackend, forbidden_scans

VARIANTS: dict[str, dict] = {
    "map": {},
    "no-map": {"use_map": False},
    "no-planning": {"use_planning": False},
}
SCHEMA = 1


def variant_settings(base: PromptSettings, variant: str) -> PromptSettings:
    if variant not in VARIANTS:
        raise MapGPTError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
    return dataclasses.replace(base, **VARIANTS[variant])


def holdout_scans(episodes: list[Episode], count: int, seed: int) -> set[str]:
    """``count`` seeded scans of the episodes, held out of training (validation)."""
    scans = sorted({ep.scan for ep in episodes})
    if count >= len(scans) and count > 0:
        raise MapGPTError(f"--holdout-scans {count} leaves no scan to train on (the episodes span {len(scans)})")
    return set(random.Random(f"holdout:{seed}").sample(scans, count))


def check_scans(data, episodes: list[Episode]) -> None:
    """No episode may come from a val-unseen scan: those judge the trained model."""
    leaked = sorted({ep.scan for ep in episodes} & forbidden_scans(data))
    if leaked:
        raise MapGPTError(f"{len(leaked)} scan(s) of the selected episodes are val-unseen scans "
                          f"({', '.join(leaked[:5])}{', ...' if len(leaked) > 5 else ''}): training data comes "
                          "from R2R train only")


@dataclass(frozen=True)
class Row:
    episode: str
    scan: str
    step: int
    variant: str
    system: str
    user: str
    target: str
    images: tuple[str, ...]
    executed: str
    labels: tuple[str, ...]
    executed_answer: str

    def to_json(self) -> dict:
        return {"id": f"{self.episode}:{self.variant}:{self.step}", "episode": self.episode, "scan": self.scan,
                "step": self.step, "variant": self.variant,
                "messages": [{"role": "system", "content": self.system}, {"role": "user", "content": self.user}],
                "target": self.target, "labels": "".join(self.labels), "images": list(self.images),
                "executed": self.executed,
                "executed_answer": None if self.executed_answer == self.target else self.executed_answer}


def rollout(env: NavEnv, agents: dict[str, MapGPTAgent], episode: Episode) -> list[Row]:
    """One episode: the first agent acts, the others render the same states."""
    names = list(agents)
    main = agents[names[0]]
    teachers = {n: a.backend for n, a in agents.items()}
    obs = env.reset(episode)
    for agent in agents.values():
        agent.reset(episode, env.graph)
    rows: list[Row] = []
    while True:
        action = main.act(obs)
        replay = STOP if action is Stop else (action.viewpoints[0] if isinstance(action, Route) else action)
        if isinstance(action, Route) and len(names) > 1:
            raise MapGPTError("variants are replayed move by move: make-data with --global-actions takes --variants map")
        for name in names[1:]:
            teachers[name].force = replay
            agents[name].act(obs)
            teachers[name].force = None
        for name in names:
            s = teachers[name].labelled.pop()
            rows.append(Row(episode.id, episode.scan, obs.step, name, s.system, s.user, s.target, s.images, s.executed,
                            s.labels, s.executed_answer))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            return rows


def make_data(data, episodes: list[Episode], build: Callable[[str, TeacherBackend], MapGPTAgent],
              teacher: Callable[[], TeacherBackend], output: Path, *, variants: list[str], holdout: int, seed: int,
              max_actions: int, settings: dict, progress: bool = True) -> dict:
    """Write ``train.jsonl``, ``heldout.jsonl`` and ``summary.json`` under ``output``.

    ``build(variant, teacher)`` makes the agent of a variant; ``teacher()`` a fresh
    teacher. Rows are in episode-id order whatever the input order."""
    from tqdm import tqdm

    check_scans(data, episodes)
    held = holdout_scans(episodes, holdout, seed)
    env = NavEnv(data.graphs, max_actions=max_actions)
    agents = {v: build(v, teacher()) for v in variants}
    output.mkdir(parents=True, exist_ok=True)
    files = {"train": output / "train.jsonl", "heldout": output / "heldout.jsonl"}
    temps = {k: p.with_suffix(".jsonl.part") for k, p in files.items()}
    counts: Counter = Counter()
    executed: Counter = Counter()
    lengths: dict[str, list[int]] = {"prompt": [], "target": []}
    sizer = agents[variants[0]].backend
    digest = hashlib.sha256()
    handles = {k: open(p, "w") for k, p in temps.items()}
    try:
        for episode in tqdm(sorted(episodes, key=lambda e: e.id), desc="make-data", unit="ep", disable=not progress):
            split = "heldout" if episode.scan in held else "train"
            for row in rollout(env, agents, episode):
                line = json.dumps(row.to_json(), ensure_ascii=False)
                handles[split].write(line + "\n")
                digest.update(line.encode())
                counts[(split, row.variant)] += 1
                executed[row.executed] += 1
                if row.variant == variants[0]:
                    lengths["prompt"].append(sizer.prompt_tokens(row.system, row.user))
                    lengths["target"].append(sizer.count_tokens(row.target))
    finally:
        for h in handles.values():
            h.close()
    for k, p in temps.items():
        p.replace(files[k])
    summary = {
        "schema": SCHEMA,
        "episodes": len(episodes),
        "variants": variants,
        "holdout_scans": sorted(held),
        "train_scans": sorted({ep.scan for ep in episodes} - held),
        "rows": {f"{split}/{variant}": n for (split, variant), n in sorted(counts.items())},
        "executed": dict(sorted(executed.items())),
        "tokens": {k: {"mean": round(sum(v) / len(v), 1), "max": max(v)} for k, v in lengths.items() if v},
        "token_unit": sizer.capabilities.token_unit,
        "sha256": digest.hexdigest(),
        "settings": settings,
    }
    (output / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def read_rows(path: Path) -> list[dict]:
    """The rows of a make-data JSONL file, each checked for the fields training reads."""
    if not path.is_file():
        raise MapGPTError(f"training data {path} does not exist (mapgpt-local make-data writes it)")
    rows = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise MapGPTError(f"{path}:{n}: not JSON ({exc.msg})") from None
            for key in ("id", "messages", "target", "variant"):
                if key not in row:
                    raise MapGPTError(f"{path}:{n}: no {key!r} field")
            rows.append(row)
    return rows
