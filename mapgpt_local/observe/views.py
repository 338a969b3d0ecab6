"""View descriptions for the two systems.

Two-stage (text): ``<{caption}>, which also includes <{objects}>`` built from an
optional captions file and an object list of the neighbour's view: the captions
file's own (imported from NavGPT's or LangNav's release) or REVERIE's
``BBoxes.json``. One-stage (images): the image file of that view.

Captions file (``<data>/captions.json`` or ``--captions FILE``)::

    {"<scan>_<viewpoint>": {"<view index 0..35>": "a caption", ...}, ...}
    {"<scan>_<viewpoint>": {"<view>": {"caption": "...", "objects": ["chair", ...]}, ...},
     "__source__": {"release": "navgpt", ...}}       (as import-observations writes it)
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from ..errors import DataError


def count_objects(names: list[str]) -> str:
    """``["wall", "bed", "wall"]`` -> ``"2 walls, bed"``: counted, merged, most frequent first."""
    counts = Counter(n.replace("#", " ").strip() for n in names if n and n.strip())
    parts = []
    for name, k in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
        parts.append(name if k == 1 else f"{k} {_plural(name)}")
    return ", ".join(parts)


def _plural(name: str) -> str:
    if name.endswith(("s", "x", "ch", "sh")):
        return name + "es"
    if name.endswith("y") and len(name) > 1 and name[-2] not in "aeiou":
        return name[:-1] + "ies"
    return name + "s"


@dataclass(frozen=True)
class ViewDescription:
    text: str
    image: Path | None = None


@dataclass
class ObjectIndex:
    """Objects per viewpoint and view index, from ``BBoxes.json``."""

    bboxes: dict

    def in_view(self, scan: str, viewpoint: str, view: int) -> list[str]:
        objects = self.bboxes.get(f"{scan}_{viewpoint}", {})
        return [o["name"] for o in objects.values() if view in o.get("visible_pos", ())]

    def around(self, scan: str, viewpoint: str) -> list[str]:
        """Objects listed at a viewpoint at all (within reach): REVERIE's 'Surroundings'."""
        objects = self.bboxes.get(f"{scan}_{viewpoint}", {})
        return [o["name"] for o in objects.values() if o.get("visible_pos")]


OBJECT_SOURCES = ("auto", "bboxes", "captions", "none")
SOURCE_KEY = "__source__"


@dataclass
class CaptionStore:
    """Captions per view, with the object lists an imported file carries, and what
    made the file (``source``: the importer's settings; None for a hand-made one)."""

    captions: dict
    source: dict | None = None
    has_objects: bool = False  # whether any view carries the file's own object list

    @classmethod
    def from_file(cls, path: Path | None, *, required: bool = False) -> "CaptionStore":
        """Captions from ``path``; a missing file is an error when ``required`` (the
        user named it), else no captions."""
        if path is not None and required and not Path(path).is_file():
            raise DataError(f"captions file {path} does not exist")
        if path is None or not Path(path).is_file():
            return cls({})
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: malformed JSON ({exc})") from None
        if not isinstance(data, dict):
            raise DataError(f"{path}: expected {{\"<scan>_<viewpoint>\": {{\"<view>\": caption}}}}")
        source = data.pop(SOURCE_KEY, None)
        has_objects = False
        for key, views in data.items():
            if not isinstance(views, dict) or not all(_is_view_entry(c) for c in views.values()):
                raise DataError(f"{path}: entry {key!r} must map view indices to caption strings "
                                "(or {\"caption\": str, \"objects\": [str]})")
            has_objects = has_objects or any(isinstance(c, dict) and "objects" in c for c in views.values())
        return cls(data, source if isinstance(source, dict) else None, has_objects)

    def _entry(self, scan: str, viewpoint: str, view: int):
        return self.captions.get(f"{scan}_{viewpoint}", {}).get(str(view))

    def get(self, scan: str, viewpoint: str, view: int) -> str | None:
        entry = self._entry(scan, viewpoint, view)
        return entry.get("caption") if isinstance(entry, dict) else entry

    def objects(self, scan: str, viewpoint: str, view: int) -> list[str] | None:
        """The file's own object list for the view, None where it has none."""
        entry = self._entry(scan, viewpoint, view)
        return entry.get("objects") if isinstance(entry, dict) else None

    def __bool__(self) -> bool:
        return bool(self.captions)


def _is_view_entry(entry) -> bool:
    if isinstance(entry, str):
        return True
    return (isinstance(entry, dict) and isinstance(entry.get("caption"), str)
            and all(isinstance(o, str) for o in entry.get("objects", [])))


@dataclass
class ImageStore:
    """Images laid out as ``<root>/<scan>/<viewpoint>/<view index>.jpg``."""

    root: Path

    def path(self, scan: str, viewpoint: str, view: int) -> Path:
        path = Path(self.root) / scan / viewpoint / f"{view}.jpg"
        if not path.is_file():
            raise DataError(f"missing image {path} (image root {self.root})")
        return path


@dataclass
class Observer:
    """Describes the view from a place toward a neighbour, for either system."""

    objects: ObjectIndex
    captions: CaptionStore
    images: ImageStore | None = None
    object_source: str = "auto"  # OBJECT_SOURCES: which object list a view's observation names

    @classmethod
    def from_data(cls, data, *, captions: Path | None = None, image_root: Path | None = None,
                  object_source: str = "auto") -> "Observer":
        """An observer over a data directory: its BBoxes objects, ``captions`` (default
        ``<data>/captions.json`` when present) and, for the one-stage system, ``image_root``.
        ``object_source``: ``auto`` (the captions file's object lists where it has
        them, else BBoxes), ``bboxes``, ``captions`` or ``none``."""
        if object_source not in OBJECT_SOURCES:
            raise DataError(f"unknown object source {object_source!r} ({', '.join(OBJECT_SOURCES)})")
        captions_store = (CaptionStore.from_file(captions, required=True) if captions is not None
                          else CaptionStore.from_file(data.root / "captions.json"))
        if object_source == "captions" and not captions_store.has_objects:
            raise DataError("--objects captions: the captions file holds no object lists "
                            "(mapgpt-local import-observations writes them)")
        return cls(ObjectIndex(data.bboxes), captions_store,
                   ImageStore(Path(image_root)) if image_root is not None else None, object_source)

    @property
    def objects_used(self) -> str:
        """Which object list the observations name: bboxes, captions or none."""
        if self.object_source == "auto":
            return "captions" if self.captions.has_objects else "bboxes"
        return self.object_source

    def view_objects(self, scan: str, viewpoint: str, view: int) -> list[str]:
        used = self.objects_used
        if used == "captions":
            return self.captions.objects(scan, viewpoint, view) or []
        return self.objects.in_view(scan, viewpoint, view) if used == "bboxes" else []

    def describe(self, scan: str, viewpoint: str, view: int) -> ViewDescription:
        caption = self.captions.get(scan, viewpoint, view)
        objects = count_objects(self.view_objects(scan, viewpoint, view))
        if caption and objects:
            text = f"<{caption}>, which also includes <{objects}>"
        elif caption:
            text = f"<{caption}>"
        elif objects:
            text = f"<{objects}>"
        else:
            text = "<nothing recognisable>"
        image = self.images.path(scan, viewpoint, view) if self.images is not None else None
        return ViewDescription(text=text, image=image)

    def surroundings(self, scan: str, viewpoint: str) -> str:
        return count_objects(self.objects.around(scan, viewpoint)) or "nothing within reach"
