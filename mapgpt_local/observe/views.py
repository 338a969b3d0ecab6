"""View descriptions for the two systems.

Two-stage (text): ``<{caption}>, which also includes <{objects}>`` built from an
optional captions file and the REVERIE ``BBoxes.json`` objects visible in the
neighbour's view. One-stage (images): the image file of that view.

Captions file (``<data>/captions.json`` or ``--captions FILE``)::

    {"<scan>_<viewpoint>": {"<view index 0..35>": "a caption", ...}, ...}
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


@dataclass
class CaptionStore:
    captions: dict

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
        for key, views in data.items():
            if not isinstance(views, dict) or not all(isinstance(c, str) for c in views.values()):
                raise DataError(f"{path}: entry {key!r} must map view indices to caption strings")
        return cls(data)

    def get(self, scan: str, viewpoint: str, view: int) -> str | None:
        return self.captions.get(f"{scan}_{viewpoint}", {}).get(str(view))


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

    @classmethod
    def from_data(cls, data, *, captions: Path | None = None, image_root: Path | None = None) -> "Observer":
        """An observer over a data directory: its BBoxes objects, ``captions`` (default
        ``<data>/captions.json`` when present) and, for the one-stage system, ``image_root``."""
        captions_store = (CaptionStore.from_file(captions, required=True) if captions is not None
                          else CaptionStore.from_file(data.root / "captions.json"))
        return cls(ObjectIndex(data.bboxes), captions_store,
                   ImageStore(Path(image_root)) if image_root is not None else None)

    def describe(self, scan: str, viewpoint: str, view: int) -> ViewDescription:
        caption = self.captions.get(scan, viewpoint, view)
        objects = count_objects(self.objects.in_view(scan, viewpoint, view))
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
