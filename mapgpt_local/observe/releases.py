"""Published text observations of every Matterport3D viewpoint, as ``captions.json``.

Two releases describe what each viewpoint's views show:

- NavGPT's (which MapGPT's two-stage system follows): ``observations_list/<scan>.json``
  with BLIP-2 captions of 8 directions, direction ``i`` looking at absolute heading
  ``45 * i`` (the simulator's heading: clockwise from +y) in three lines ``down:``,
  ``middle:``, ``top:`` (elevations -30, 0, +30); ``observations_list_summarized/``
  with one sentence per direction; ``objects_list/`` with the objects of each
  direction (name, heading, distance).
- LangNav's: ``r2r_blip_DETR_vis2text/<scan>.json`` with a BLIP caption and DETR
  detections for each of the simulator's 36 views, keyed by view index.

A simulator view ``v`` looks at heading ``30 * (v % 12)`` and elevation level
``v // 12`` (0: -30, 1: 0, 2: +30). A NavGPT direction covers headings
``45 * i +- 22.5``, so view ``v`` takes direction ``(int((30 * (v % 12) - 22.5) // 45)
+ 1) % 8``, the rule NavGPT itself places a neighbour by, and the line of its
elevation. The output holds, per ``"<scan>_<viewpoint>"`` and view ``"0".."35"``,
``{"caption": str, "objects": [name, ...]}`` (objects only where asked for), and a
``"__source__"`` entry saying which release and options made it.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path

from ..errors import DataError

SOURCE_KEY = "__source__"
ELEVATION_LINES = ("down", "middle", "top")  # elevation levels 0, 1, 2 (-30, 0, +30 degrees)
NAVGPT_TEXTS = ("elevation", "direction", "summary")
_REPEAT = re.compile(r"_\d+$")


def navgpt_direction(view: int) -> int:
    """The NavGPT direction (0..7, heading ``45 * i``) a simulator view looks into."""
    heading = 30 * (view % 12)
    return (int((heading - 22.5) // 45) + 1) % 8


@dataclass(frozen=True)
class ImportSettings:
    """What goes into the imported observations."""

    release: str  # "navgpt" or "langnav"
    text: str = "elevation"  # navgpt: the view's own BLIP-2 line, the direction's three lines, or its summary
    objects: bool = True  # navgpt: the direction's object list; langnav: the view's DETR detections
    max_distance: float | None = None  # navgpt: objects within this many metres only
    min_confidence: float = 0.0  # langnav: detections at least this confident

    def __post_init__(self):
        if self.release not in ("navgpt", "langnav"):
            raise DataError(f"unknown observation release {self.release!r} (navgpt or langnav)")
        if self.text not in NAVGPT_TEXTS:
            raise DataError(f"unknown NavGPT text {self.text!r} ({', '.join(NAVGPT_TEXTS)})")


def release_files(settings: ImportSettings, root: Path) -> dict[str, Path]:
    """The release's folders under ``root``, each checked to exist."""
    root = Path(root)
    if settings.release == "langnav":
        folders = {"views": root / "r2r_blip_DETR_vis2text"}
        if not folders["views"].is_dir() and any(root.glob("*.json")):
            folders["views"] = root  # given the folder itself
    else:
        folders = {"captions": root / ("observations_list_summarized" if settings.text == "summary"
                                       else "observations_list")}
        if settings.objects:
            folders["objects"] = root / "objects_list"
    for name, folder in folders.items():
        if not folder.is_dir():
            raise DataError(f"{folder} does not exist: --{settings.release} takes the release's folder "
                            f"({'observations_list/, objects_list/' if settings.release == 'navgpt' else 'r2r_blip_DETR_vis2text/'})")
    return folders


def _read(path: Path) -> dict:
    if not path.is_file():
        raise DataError(f"{path} is missing from the release")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected an object keyed by viewpoint")
    return data


def _navgpt_lines(text, path: Path, viewpoint: str, direction: int) -> dict[str, str]:
    if not isinstance(text, str):
        raise DataError(f"{path}: viewpoint {viewpoint} direction {direction} is not a string")
    lines = {}
    for line in text.splitlines():
        name, sep, caption = line.partition(":")
        if sep and name.strip() in ELEVATION_LINES:
            lines[name.strip()] = caption.strip()
    missing = [n for n in ELEVATION_LINES if n not in lines]
    if missing:
        raise DataError(f"{path}: viewpoint {viewpoint} direction {direction} has no {missing[0]!r} line")
    return lines


def _directions(entry, path: Path, viewpoint: str, kind: type) -> list:
    if not isinstance(entry, list) or len(entry) != 8 or not all(isinstance(d, kind) for d in entry):
        raise DataError(f"{path}: viewpoint {viewpoint} must hold 8 directions "
                        f"({'strings' if kind is str else 'objects'}), one per 45 degrees")
    return entry


def _object_names(direction: dict, path: Path, viewpoint: str, max_distance: float | None) -> list[str]:
    names = []
    for name, where in direction.items():
        if not isinstance(where, dict) or "distance" not in where:
            raise DataError(f"{path}: viewpoint {viewpoint} object {name!r} has no distance")
        if max_distance is None or float(where["distance"]) <= max_distance:
            names.append(_REPEAT.sub("", name).strip())
    return [n for n in names if n]


def navgpt_scan(settings: ImportSettings, folders: dict[str, Path], scan: str, viewpoints: list[str]) -> dict:
    captions_path = folders["captions"] / f"{scan}.json"
    captions = _read(captions_path)
    objects_path = folders.get("objects") and folders["objects"] / f"{scan}.json"
    objects = _read(objects_path) if objects_path else {}
    out = {}
    for viewpoint in viewpoints:
        if viewpoint not in captions:
            raise DataError(f"{captions_path}: viewpoint {viewpoint} is missing")
        texts = _directions(captions[viewpoint], captions_path, viewpoint, str)
        if objects_path and viewpoint not in objects:
            raise DataError(f"{objects_path}: viewpoint {viewpoint} is missing")
        lists = _directions(objects[viewpoint], objects_path, viewpoint, dict) if objects_path else None
        per_direction = []
        for i, text in enumerate(texts):
            if settings.text == "summary":
                if not text.strip():
                    raise DataError(f"{captions_path}: viewpoint {viewpoint} direction {i} is empty")
                per_direction.append({level: text.strip() for level in ELEVATION_LINES})
            else:
                lines = _navgpt_lines(text, captions_path, viewpoint, i)
                joined = "; ".join(f"{n}: {lines[n]}" for n in ELEVATION_LINES)
                per_direction.append(lines if settings.text == "elevation" else dict.fromkeys(ELEVATION_LINES, joined))
        views = {}
        for view in range(36):
            direction = navgpt_direction(view)
            entry = {"caption": per_direction[direction][ELEVATION_LINES[view // 12]]}
            if lists is not None:
                entry["objects"] = _object_names(lists[direction], objects_path, viewpoint, settings.max_distance)
            views[str(view)] = entry
        out[f"{scan}_{viewpoint}"] = views
    return out


def langnav_scan(settings: ImportSettings, folders: dict[str, Path], scan: str, viewpoints: list[str]) -> dict:
    path = folders["views"] / f"{scan}.json"
    data = _read(path)
    out = {}
    for viewpoint in viewpoints:
        if viewpoint not in data:
            raise DataError(f"{path}: viewpoint {viewpoint} is missing")
        entry = data[viewpoint]
        if not isinstance(entry, dict) or set(entry) != {str(v) for v in range(36)}:
            raise DataError(f"{path}: viewpoint {viewpoint} must hold views \"0\"..\"35\"")
        views = {}
        for view in range(36):
            record = entry[str(view)]
            caption = record.get("global_cap") if isinstance(record, dict) else None
            if not isinstance(caption, str) or not caption.strip():
                raise DataError(f"{path}: viewpoint {viewpoint} view {view} has no global_cap caption")
            views[str(view)] = {"caption": caption.strip()}
            if settings.objects:
                detections = record.get("dense_cap") or []
                try:
                    views[str(view)]["objects"] = [d["obj_class"].strip() for d in detections
                                                   if float(d["confidence"]) >= settings.min_confidence]
                except (KeyError, TypeError, ValueError, AttributeError):
                    raise DataError(f"{path}: viewpoint {viewpoint} view {view} has a malformed detection "
                                    "(obj_class, confidence)") from None
        out[f"{scan}_{viewpoint}"] = views
    return out


def import_observations(settings: ImportSettings, release: Path, data, output: Path,
                        scans: list[str] | None = None, progress: bool = True) -> dict:
    """Read the release for every included viewpoint of ``scans`` (default: every
    scan of ``data``'s connectivity) and write ``output`` whole, or nothing: a
    missing or malformed release file stops the import naming the file and
    viewpoint. Returns counts."""
    from tqdm import tqdm

    folders = release_files(settings, release)
    scans = scans or data.graphs.scans()
    unknown = [s for s in scans if s not in data.graphs.scans()]
    if unknown:
        raise DataError(f"scan {unknown[0]} is not in {data.root / 'connectivity'}")
    read_scan = navgpt_scan if settings.release == "navgpt" else langnav_scan
    out: dict = {SOURCE_KEY: {**asdict(settings), "release_folder": Path(release).name}}
    for scan in tqdm(scans, desc=f"import {settings.release}", unit="scan", disable=not progress):
        out.update(read_scan(settings, folders, scan, data.graphs[scan].viewpoints))
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(f".{output.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(out, separators=(",", ":")))
        tmp.replace(output)
    finally:
        tmp.unlink(missing_ok=True)
    return {"scans": len(scans), "viewpoints": len(out) - 1, "views": 36 * (len(out) - 1)}
