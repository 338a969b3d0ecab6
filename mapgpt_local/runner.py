"""Run an agent over episodes; write predictions, a submission and metrics; resume."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from .agents.base import Agent
from .data.datasets import DataDir, read_json
from .data.episodes import Episode
from .errors import DataError, MapGPTError
from .metrics import aggregate, score_episode
from .sim.env import NavEnv

PREDS = "preds.jsonl"
EPISODES = "episodes"
SUBMISSION = "submission.json"
METRICS = "metrics.json"
CONFIG = "config.json"


@dataclass
class EpisodeResult:
    episode: Episode
    trajectory: list[tuple[str, float, float]]
    scores: dict
    record: dict

    def to_json(self) -> dict:
        return {
            "instr_id": self.episode.id,
            "scan": self.episode.scan,
            "trajectory": [list(t) for t in self.trajectory],
            "scores": self.scores,
            "agent": self.record,
        }


def run_episode(env: NavEnv, agent: Agent, episode: Episode) -> EpisodeResult:
    obs = env.reset(episode)
    agent.reset(episode, env.graph)
    done = False
    while not done:
        obs, _, terminated, truncated, _ = env.step(agent.act(obs))
        done = terminated or truncated
    path = [vp for vp, _, _ in env.trajectory]
    return EpisodeResult(episode, list(env.trajectory), score_episode(env.graph, episode, path), agent.episode_record())


def episode_log_path(output: Path, instr_id: str) -> Path:
    return Path(output) / EPISODES / f"{instr_id.replace('/', '_')}.json"


def write_episode_log(output: Path, row: dict) -> None:
    """Move an agent's bulky per-step record (prompts, raw outputs) out of the preds row."""
    agent = row.get("agent") or {}
    if "steps" not in agent:
        return
    log = {"instr_id": row["instr_id"], "scan": row["scan"], "system": agent.pop("system", ""), "steps": agent.pop("steps")}
    path = episode_log_path(output, row["instr_id"])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(log, indent=1) + "\n")


def read_preds(path: Path) -> dict[str, dict]:
    """Finished episodes of an earlier run; a line cut short by a kill is reported and dropped."""
    done: dict[str, dict] = {}
    if not path.is_file():
        return done
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                print(f"warning: {path}: dropping a truncated last line (an interrupted write)", file=sys.stderr)
                continue
            raise DataError(f"{path}: line {i + 1} is not valid JSON") from None
        done[row["instr_id"]] = row
    return done


def check_config(output: Path, config: dict) -> None:
    """Refuse to resume a run directory made with different settings."""
    path = output / CONFIG
    if path.is_file():
        old = json.loads(path.read_text())
        diff = {k: (old.get(k), v) for k, v in config.items() if old.get(k) != v}
        if diff:
            raise MapGPTError(
                f"{output} holds a run with other settings ({', '.join(f'{k}: {a!r} -> {b!r}' for k, (a, b) in diff.items())}); "
                "use a new --output directory"
            )
    else:
        output.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")


def write_outputs(output: Path, episodes: list[Episode], rows: dict[str, dict], extra_metrics: dict | None = None) -> dict:
    ordered = [rows[ep.id] for ep in episodes if ep.id in rows]
    submission = [{"instr_id": r["instr_id"], "trajectory": r["trajectory"]} for r in ordered]
    (output / SUBMISSION).write_text(json.dumps(submission) + "\n")
    metrics = aggregate([r["scores"] for r in ordered])
    metrics.update(extra_metrics or {})
    (output / METRICS).write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def run(
    data: DataDir,
    episodes: list[Episode],
    agent: Agent,
    output: Path,
    *,
    config: dict,
    max_actions: int = 15,
    progress: bool = True,
    summarize=None,
) -> dict:
    """Run ``agent`` on every episode not yet in ``output/preds.jsonl``.

    Each finished episode is appended at once, so a killed run loses at most the
    episode in flight and a rerun with the same settings resumes. ``summarize``
    turns the finished rows into extra metrics (the MapGPT agent's token counts).
    """
    output = Path(output)
    check_config(output, config)
    rows = read_preds(output / PREDS)
    # rewrite what was read, so a line cut short by a kill is not appended to
    (output / PREDS).write_text("".join(json.dumps(r) + "\n" for r in rows.values()))
    todo = [ep for ep in episodes if ep.id not in rows]
    env = NavEnv(data.graphs, max_actions=max_actions)
    started = time.perf_counter()
    with open(output / PREDS, "a") as fh, tqdm(
        total=len(episodes), initial=len(episodes) - len(todo), desc=agent.name, unit="ep", disable=not progress
    ) as bar:
        for ep in todo:
            row = run_episode(env, agent, ep).to_json()
            write_episode_log(output, row)
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            rows[ep.id] = row
            bar.update(1)
    extra = summarize([rows[ep.id] for ep in episodes]) if summarize else {}
    extra["wall_seconds"] = round(time.perf_counter() - started, 3)
    return write_outputs(output, episodes, rows, extra)


def score_submission(data: DataDir, episodes: list[Episode], submission_path: Path) -> tuple[dict, list[dict]]:
    """Score a standard R2R-format submission against ``episodes``."""
    rows = read_json(Path(submission_path))
    if not isinstance(rows, list):
        raise DataError(f"{submission_path}: expected a list of {{instr_id, trajectory}}")
    by_id = {ep.id: ep for ep in episodes}
    scores = []
    for i, row in enumerate(rows):
        try:
            instr_id, traj = str(row["instr_id"]), row["trajectory"]
        except (KeyError, TypeError):
            raise DataError(f"{submission_path}: entry {i} needs 'instr_id' and 'trajectory'") from None
        if instr_id not in by_id:
            raise DataError(f"{submission_path}: entry {i}: unknown instr_id {instr_id!r} for this dataset/split")
        ep = by_id[instr_id]
        graph = data.graphs[ep.scan]
        path = [t[0] if isinstance(t, (list, tuple)) else t for t in traj]
        for vp in path:
            if vp not in graph:
                raise DataError(f"{submission_path}: entry {i} ({instr_id}): viewpoint {vp} not in scan {ep.scan}")
        try:
            scores.append(score_episode(graph, ep, path))
        except ValueError as exc:
            raise DataError(f"{submission_path}: entry {i}: {exc}") from None
    metrics = aggregate(scores)
    metrics["missing"] = len(episodes) - len({s["instr_id"] for s in scores})
    return metrics, scores
