"""Deterministic episode sampling."""

from __future__ import annotations

import hashlib
import random
from collections import defaultdict
from typing import TYPE_CHECKING

from ..errors import DataError
from .episodes import Episode

if TYPE_CHECKING:
    from .datasets import DataDir


def sample_episodes(
    episodes: list[Episode],
    *,
    sample: int | None = None,
    per_scene: int | None = None,
    seed: int = 0,
    limit: int | None = None,
) -> list[Episode]:
    """Select episodes reproducibly.

    ``per_scene=K`` keeps K seeded-random instructions from each scan (all of a
    scan's when it has fewer); ``sample=N`` then keeps N seeded-random episodes;
    ``limit=N`` finally keeps the first N. Output order follows the input order.
    """
    rng = random.Random(seed)
    chosen = list(episodes)
    if per_scene is not None:
        by_scan: dict[str, list[Episode]] = defaultdict(list)
        for ep in chosen:
            by_scan[ep.scan].append(ep)
        keep: set[str] = set()
        for scan in sorted(by_scan):
            group = by_scan[scan]
            keep.update(ep.id for ep in rng.sample(group, min(per_scene, len(group))))
        chosen = [ep for ep in chosen if ep.id in keep]
    if sample is not None and sample < len(chosen):
        keep = {ep.id for ep in rng.sample(chosen, sample)}
        chosen = [ep for ep in chosen if ep.id in keep]
    if limit is not None:
        chosen = chosen[:limit]
    return chosen


def shard_of(episode_id: str, shards: int) -> int:
    """The shard (1..``shards``) an episode belongs to: a hash of its id, so the same
    on every machine and whatever else is selected."""
    digest = hashlib.sha256(episode_id.encode()).digest()
    return int.from_bytes(digest[:8], "big") % shards + 1


def shard_episodes(episodes: list[Episode], index: int, shards: int) -> list[Episode]:
    """The ``index``-th of ``shards`` parts of ``episodes`` (1-based), in their order."""
    if not 1 <= index <= shards:
        raise ValueError(f"shard {index}/{shards}: the index must be from 1 to {shards}")
    return [ep for ep in episodes if shard_of(ep.id, shards) == index]


def select_episodes(data: "DataDir", dataset: str, split: str, *, sample=None, per_scene=None, seed=0, limit=None,
                    scans=None):
    """The episodes a run's selection options pick, in order (shards aside);
    ``scans`` (comma-joined) keeps those scans' episodes before sampling."""
    from .datasets import load_episodes

    pool = load_episodes(data, dataset, split)
    if scans:
        wanted = {s.strip() for s in scans.split(",") if s.strip()}
        unknown = sorted(wanted - {ep.scan for ep in pool})
        if unknown:
            raise DataError(f"--scans: no episodes of {dataset} {split} in scan(s) {', '.join(unknown)}")
        pool = [ep for ep in pool if ep.scan in wanted]
    episodes = sample_episodes(pool, sample=sample, per_scene=per_scene, seed=seed, limit=limit)
    if not episodes:
        raise DataError(f"no episodes selected from {dataset} {split} in {data.root}")
    return episodes
