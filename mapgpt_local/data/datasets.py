"""R2R and REVERIE loaders for any directory in the ``vln-data`` layout.

::

    <root>/connectivity/<scan>_connectivity.json
    <root>/R2R/R2R_<split>.json
    <root>/REVERIE/REVERIE_<split>.json
    <root>/REVERIE/BBoxes.json
    <root>/captions.json            (optional; see observe/captions.py)
    <root>/images/<scan>/<viewpoint>/<view>.jpg   (optional, one-stage system)
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from ..errors import DataError
from ..sim.graph import GraphStore
from .episodes import Episode

DATA_ENV_VAR = "MAPGPT_DATA"
TASK_DIRS = {"r2r": "R2R", "reverie": "REVERIE"}


def demo_data_dir() -> Path:
    """The embedded demo environment shipped inside the package."""
    return Path(__file__).resolve().parent / "demo"


def default_data_dir() -> Path:
    """``$MAPGPT_DATA`` when set, else the embedded demo environment."""
    env = os.environ.get(DATA_ENV_VAR)
    return Path(env) if env else demo_data_dir()


def read_json(path: Path):
    if not path.is_file():
        raise DataError(f"missing file: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: malformed JSON ({exc})") from None


@dataclass
class DataDir:
    """A data directory: graphs, splits and per-viewpoint annotations."""

    root: Path
    graphs: GraphStore = field(init=False)

    def __post_init__(self):
        self.root = Path(self.root)
        if not self.root.is_dir():
            raise DataError(f"data directory {self.root} does not exist")
        self.graphs = GraphStore(self.root / "connectivity")

    @property
    def is_demo(self) -> bool:
        return self.root.resolve() == demo_data_dir()

    def split_file(self, task: str, split: str) -> Path:
        sub = TASK_DIRS[task]
        return self.root / sub / f"{sub}_{split}.json"

    @property
    def bboxes_file(self) -> Path:
        return self.root / "REVERIE" / "BBoxes.json"

    @cached_property
    def bboxes(self) -> dict:
        """REVERIE ``BBoxes.json``: ``{"<scan>_<vp>": {objId: {"name": ..., "visible_pos": [...]}}}``;
        empty when absent. Every entry is checked, so a malformed one is named here."""
        path = self.bboxes_file
        if not path.is_file():
            return {}
        data = read_json(path)
        if not isinstance(data, dict):
            raise DataError(f"{path}: expected an object keyed \"<scan>_<viewpoint>\"")
        for key, objects in data.items():
            if not isinstance(objects, dict):
                raise DataError(f"{path}: entry {key!r} is not an object of objects by id")
            for obj_id, obj in objects.items():
                if not isinstance(obj, dict):
                    raise DataError(f"{path}: entry {key!r}, object {obj_id!r} is not an object")
                if not isinstance(obj.get("name", ""), str):
                    raise DataError(f"{path}: entry {key!r}, object {obj_id!r}: 'name' is not a string")
                visible = obj.get("visible_pos", [])
                if not isinstance(visible, list) or not all(isinstance(v, int) for v in visible):
                    raise DataError(f"{path}: entry {key!r}, object {obj_id!r}: 'visible_pos' is not a list of view indices")
        return data

    @cached_property
    def object_viewpoints(self) -> dict[tuple[str, str], frozenset[str]]:
        """``(scan, objId) -> viewpoints`` from which the object is visible."""
        index: dict[tuple[str, str], set[str]] = {}
        # keys are "<scan>_<viewpoint>"; scan ids (Matterport and demo) contain no "_"
        for key, objects in self.bboxes.items():
            scan, _, vp = key.partition("_")
            for obj_id, obj in objects.items():
                if obj.get("visible_pos"):
                    index.setdefault((scan, str(obj_id)), set()).add(vp)
        return {k: frozenset(v) for k, v in index.items()}


def _episodes_from_entry(task: str, entry: dict, source: Path, i: int, data: DataDir) -> list[Episode]:
    where = f"{source}: entry {i}"
    try:
        scan, path, heading, instructions = entry["scan"], entry["path"], entry["heading"], entry["instructions"]
        path_id = entry["path_id"]
    except KeyError as exc:
        raise DataError(f"{where} has no field {exc.args[0]!r}") from None
    where = f"{source}: entry {i} (path_id {path_id})"
    if not isinstance(path, list) or not path:
        raise DataError(f"{where}: 'path' must be a non-empty list of viewpoint ids")
    try:
        graph = data.graphs[scan]
    except DataError as exc:
        raise DataError(f"{where}: {exc}") from None
    for vp in path:
        if vp not in graph:
            raise DataError(f"{where}: path viewpoint {vp} is not in the graph of scan {scan}")
    obj_id = None
    goals: frozenset[str] = frozenset()
    if task == "reverie":
        if "objId" not in entry:
            raise DataError(f"{where} has no field 'objId'")
        obj_id = str(entry["objId"])
        base_id = entry.get("id", f"{path_id}_{obj_id}")
        if not data.bboxes_file.is_file():
            raise DataError(f"{where}: REVERIE needs {data.bboxes_file} (the objects per viewpoint that define "
                            "success), which does not exist")
        goals = data.object_viewpoints.get((scan, obj_id), frozenset())
        if not goals:
            raise DataError(
                f"{where}: object {obj_id} of scan {scan} is visible from no viewpoint in "
                f"{data.root / 'REVERIE' / 'BBoxes.json'}"
            )
    else:
        base_id = str(path_id)
    if isinstance(heading, bool) or not isinstance(heading, (int, float)) or not math.isfinite(heading):
        raise DataError(f"{where}: 'heading' must be a number (radians), not {heading!r}")
    if not isinstance(instructions, list) or not all(isinstance(t, str) for t in instructions):
        raise DataError(f"{where}: 'instructions' must be a list of strings")
    return [
        Episode(
            id=f"{base_id}_{k}",
            task=task,
            scan=scan,
            path_id=path_id,
            instruction=str(text).strip(),
            path=tuple(path),
            heading=float(heading),
            obj_id=obj_id,
            goal_viewpoints=goals,
        )
        for k, text in enumerate(instructions)
    ]


def load_split(data: DataDir, task: str, split: str) -> list[Episode]:
    if task not in TASK_DIRS:
        raise DataError(f"unknown task {task!r}; expected one of {sorted(TASK_DIRS)}")
    source = data.split_file(task, split)
    if not source.is_file():
        hint = " (no data directory given: the embedded demo only has split 'demo'; pass --data-dir or set $MAPGPT_DATA)" if data.is_demo else ""
        raise DataError(f"missing file: {source}{hint}")
    entries = read_json(source)
    if not isinstance(entries, list):
        raise DataError(f"{source}: expected a list of paths")
    if not entries:
        raise DataError(f"{source}: the split file holds no paths")
    episodes: list[Episode] = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise DataError(f"{source}: entry {i} is not an object")
        episodes.extend(_episodes_from_entry(task, entry, source, i, data))
    return episodes


def load_episodes(data: DataDir, dataset: str, splits: str | list[str]) -> list[Episode]:
    """Episodes of ``dataset`` (``r2r``, ``reverie`` or ``demo``) for comma-joined splits.

    ``demo`` is both demo tasks, R2R-style then REVERIE-style, from split ``demo``.
    """
    if isinstance(splits, str):
        splits = [s.strip() for s in splits.split(",") if s.strip()]
    if dataset == "demo":
        return [ep for task in ("r2r", "reverie") for split in splits for ep in load_split(data, task, split)]
    if dataset not in TASK_DIRS:
        raise DataError(f"unknown dataset {dataset!r}; expected demo, r2r or reverie")
    episodes = [ep for split in splits for ep in load_split(data, dataset, split)]
    seen: set[str] = set()
    for ep in episodes:
        if ep.id in seen:
            raise DataError(f"duplicate episode id {ep.id} across splits {','.join(splits)}")
        seen.add(ep.id)
    return episodes
