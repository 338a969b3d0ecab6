"""Run an agent over episodes; write predictions, a submission and metrics; resume."""

from __future__ import annotations

import concurrent.futures
import math
import queue
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from .agents.base import Agent
from .data.datasets import DataDir, read_json
from .data.episodes import Episode
from .errors import DataError, EpisodeError, ModelError
from .mapgpt.record import NOT_ASKED, EpisodeRecord
from .metrics import aggregate, score_episode
from .rundir import FAILURES, LOCAL, METRICS, PREDS, SUBMISSION, RunDir, atomic_write_json
from .provenance import code_version
from .sim.env import NavEnv

@dataclass
class SlowdownWatch:
    """Says once, in one line, when model calls run far slower than the run's own
    first ones: another process on the same cores (llama.cpp's threads wait by
    spinning, so two model processes slow each other about tenfold)."""

    baseline_steps: int = 5
    factor: float = 4.0
    floor_seconds: float = 1.0
    _first: list[float] = field(default_factory=list)
    warned: bool = False

    def observe(self, seconds: list[float]) -> str | None:
        """One episode's seconds per model call; the warning when it is the first slow one."""
        if len(self._first) < self.baseline_steps:
            self._first.extend(seconds[: self.baseline_steps - len(self._first)])
            return None
        if self.warned or not seconds:
            return None
        usual = sorted(self._first)[len(self._first) // 2]
        now = sorted(seconds)[len(seconds) // 2]
        if now > max(self.factor * usual, self.floor_seconds):
            self.warned = True
            return (f"warning: model calls now take {now:.1f} s against {usual:.1f} s at the start of this run: "
                    "is another process using these cores? (--threads N to share them)")
        return None


def step_seconds(row: dict) -> list[float]:
    """The seconds of an episode's model calls, from its row before the log is split off."""
    steps = (row.get("agent") or {}).get("steps") or []
    return [s["seconds"] for s in steps if s.get("stop_reason") != NOT_ASKED]


@dataclass
class EpisodeResult:
    episode: Episode
    trajectory: list[tuple[str, float, float]]
    scores: dict
    record: EpisodeRecord | None

    def to_json(self) -> dict:
        return {
            "instr_id": self.episode.id,
            "scan": self.episode.scan,
            "trajectory": [list(t) for t in self.trajectory],
            "scores": self.scores,
            "agent": self.record.to_json() if self.record is not None else {},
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


def check_reachable(data: DataDir, episodes: list[Episode]) -> None:
    """Refuse episodes whose goal cannot be reached from their start (their NE would be
    infinite), naming them."""
    bad = [ep for ep in episodes
           if math.isinf(data.graphs[ep.scan].distance(ep.start, ep.goal))]
    if bad:
        names = ", ".join(f"{ep.id} ({ep.start} -> {ep.goal} in {ep.scan})" for ep in bad[:5])
        raise DataError(f"{len(bad)} episode(s) have a goal unreachable from their start: {names}")


def write_outputs(rundir: RunDir, episodes: list[Episode], rows: dict[str, dict], extra_metrics: dict | None = None) -> dict:
    ordered = [rows[ep.id] for ep in episodes if ep.id in rows]
    submission = [{"instr_id": r["instr_id"], "trajectory": r["trajectory"]} for r in ordered]
    atomic_write_json(rundir.file(SUBMISSION), submission)
    metrics = aggregate([r["scores"] for r in ordered])
    metrics.update(extra_metrics or {})
    atomic_write_json(rundir.file(METRICS), metrics, indent=2)
    return metrics


def run(
    data: DataDir,
    episodes: list[Episode],
    agent: Agent | list[Agent],
    output: Path,
    *,
    config: dict,
    max_actions: int = 15,
    progress: bool = True,
    summarize=None,
    fail_fast: bool = False,
) -> dict:
    """Run ``agent`` on every episode not yet in ``output/preds.jsonl``.

    The directory is locked for the run; each finished episode is appended at once
    (so a killed run loses at most the episodes in flight) and a rerun with the same
    settings resumes. An episode that fails on its own (``EpisodeError``, or a model
    error while it runs) is recorded in ``failures.jsonl`` with its reason and the
    run goes on, unless ``fail_fast``; a resume tries it again. ``summarize`` turns
    the finished rows into extra metrics (the MapGPT agent's token counts).

    A list of agents runs that many episodes in flight, one thread each (their
    backends must be safe to use side by side: separate models, or one server).
    An episode's result depends only on the episode, never on which agent ran it
    or what ran beside it; ``preds.jsonl`` is in finishing order, the submission
    and metrics in the episodes' order.
    """
    agents = agent if isinstance(agent, list) else [agent]
    rundir = RunDir(output)
    check_reachable(data, episodes)
    with rundir.lock():
        note = rundir.check_identity(config)
        atomic_write_json(rundir.file(LOCAL), {"data_dir": str(data.root.resolve())})
        if note:
            print(note, file=sys.stderr)
        rows = rundir.finished()
        failures: dict[str, dict] = {}
        todo = [ep for ep in episodes if ep.id not in rows]
        started = time.perf_counter()
        watch = SlowdownWatch()
        code = code_version()
        with tqdm(total=len(episodes), initial=len(episodes) - len(todo), desc=agents[0].name, unit="ep",
                  disable=not progress) as bar:
            for ep, row, exc in _outcomes(data, agents, todo, max_actions):
                if exc is not None:
                    if fail_fast:
                        raise exc
                    reason = str(exc) if ep.id in str(exc) else f"episode {ep.id}: {exc}"
                    tqdm.write(f"warning: {reason} (recorded in {FAILURES}; the run goes on)", file=sys.stderr)
                    failures[ep.id] = {"instr_id": ep.id, "scan": ep.scan, "reason": reason}
                else:
                    row["code"] = code
                    slow = watch.observe(step_seconds(row))
                    if slow:
                        tqdm.write(slow, file=sys.stderr)
                    rundir.write_episode_log(row)
                    rundir.append(PREDS, row)
                    rows[ep.id] = row
                bar.update(1)
        rundir.write_failures(failures)
        extra = summarize([rows[ep.id] for ep in episodes if ep.id in rows]) if summarize else {}
        extra["failed"] = len(failures)
        extra["wall_seconds"] = round(time.perf_counter() - started, 3)
        return write_outputs(rundir, episodes, rows, extra)


def _attempt(env: NavEnv, agent: Agent, ep: Episode):
    try:
        return ep, run_episode(env, agent, ep).to_json(), None
    except (EpisodeError, ModelError) as exc:
        return ep, None, exc


def _outcomes(data: DataDir, agents: list[Agent], todo: list[Episode], max_actions: int):
    """``(episode, row, None)`` or ``(episode, None, episode error)`` per episode, as they
    finish; any other error stops the run (episodes in flight are finished first)."""
    if len(agents) == 1:
        env = NavEnv(data.graphs, max_actions=max_actions)
        for ep in todo:
            yield _attempt(env, agents[0], ep)
        return
    free: queue.Queue = queue.Queue()
    for a in agents:
        free.put((a, NavEnv(data.graphs, max_actions=max_actions)))

    def work(ep: Episode):
        worker = free.get()
        try:
            return _attempt(worker[1], worker[0], ep)
        finally:
            free.put(worker)

    with concurrent.futures.ThreadPoolExecutor(max_workers=len(agents), thread_name_prefix="episode") as pool:
        futures = [pool.submit(work, ep) for ep in todo]
        try:
            for future in concurrent.futures.as_completed(futures):
                yield future.result()
        finally:
            for f in futures:
                f.cancel()  # the ones not started; those in flight finish before the pool closes


def score_submission(data: DataDir, episodes: list[Episode], submission_path: Path) -> tuple[dict, list[dict]]:
    """Score a standard R2R-format submission against ``episodes``."""
    rows = read_json(Path(submission_path))
    if not isinstance(rows, list):
        raise DataError(f"{submission_path}: expected a list of {{instr_id, trajectory}}")
    if not rows:
        raise DataError(f"{submission_path}: the submission is empty (no entries to score)")
    by_id = {ep.id: ep for ep in episodes}
    scores = []
    seen: dict[str, int] = {}
    for i, row in enumerate(rows):
        try:
            instr_id, traj = str(row["instr_id"]), row["trajectory"]
        except (KeyError, TypeError):
            raise DataError(f"{submission_path}: entry {i} needs 'instr_id' and 'trajectory'") from None
        if instr_id not in by_id:
            raise DataError(f"{submission_path}: entry {i}: unknown instr_id {instr_id!r} for this dataset/split")
        if instr_id in seen:
            raise DataError(f"{submission_path}: entry {i} repeats instr_id {instr_id!r} (first at entry {seen[instr_id]})")
        seen[instr_id] = i
        ep = by_id[instr_id]
        check_reachable(data, [ep])
        graph = data.graphs[ep.scan]
        if not isinstance(traj, list) or not traj:
            raise DataError(f"{submission_path}: entry {i} ({instr_id}): 'trajectory' must be a non-empty list")
        path = []
        for j, t in enumerate(traj):
            vp = t[0] if isinstance(t, (list, tuple)) and t else t
            if not isinstance(vp, str):
                raise DataError(f"{submission_path}: entry {i} ({instr_id}): trajectory element {j} is {t!r}, "
                                "not a viewpoint id or [viewpoint, heading, elevation]")
            if vp not in graph:
                raise DataError(f"{submission_path}: entry {i} ({instr_id}): viewpoint {vp} not in scan {ep.scan}")
            path.append(vp)
        try:
            scores.append(score_episode(graph, ep, path))
        except ValueError as exc:
            raise DataError(f"{submission_path}: entry {i}: {exc}") from None
    metrics = aggregate(scores)
    metrics["missing"] = len(episodes) - len(seen)
    return metrics, scores
