"""Builds the embedded demo environment: a small two-floor house in the vln-data layout.

Run ``python -m mapgpt_local.data.demo_house`` to regenerate ``data/demo/``;
a test checks the committed files equal this builder's output.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from ..sim.geometry import elevation_between, heading_between, heading_bin, elevation_level, view_index

SCAN = "demohouse01"
FLOOR1, FLOOR2 = 1.5, 4.5

# name: (x, y, z, room)
PLACES = {
    "hall_door": (0.0, 0.0, FLOOR1, "entrance hall"),
    "hall_inner": (0.0, 2.5, FLOOR1, "entrance hall"),
    "corridor_south": (0.0, 5.0, FLOOR1, "corridor"),
    "corridor_mid": (0.0, 8.0, FLOOR1, "corridor"),
    "corridor_north": (0.0, 11.0, FLOOR1, "corridor"),
    "living_east": (-3.0, 4.0, FLOOR1, "living room"),
    "living_west": (-5.5, 5.5, FLOOR1, "living room"),
    "living_north": (-3.0, 7.5, FLOOR1, "living room"),
    "kitchen_door": (3.0, 4.5, FLOOR1, "kitchen"),
    "kitchen_counter": (5.5, 5.0, FLOOR1, "kitchen"),
    "kitchen_island": (4.0, 7.5, FLOOR1, "kitchen"),
    "dining_south": (3.5, 10.0, FLOOR1, "dining room"),
    "dining_north": (5.5, 11.5, FLOOR1, "dining room"),
    "bath_down": (-3.0, 11.0, FLOOR1, "bathroom"),
    "stairs_bottom": (-1.0, 13.5, FLOOR1, "staircase"),
    "stairs_mid": (-1.0, 16.0, 3.0, "staircase"),
    "stairs_top": (1.5, 16.0, FLOOR2, "staircase"),
    "landing_north": (1.5, 13.0, FLOOR2, "landing"),
    "landing_south": (1.5, 9.5, FLOOR2, "landing"),
    "bedroom_door": (-1.5, 9.0, FLOOR2, "bedroom"),
    "bedroom_bed": (-4.0, 8.0, FLOOR2, "bedroom"),
    "bedroom_window": (-3.5, 5.5, FLOOR2, "bedroom"),
    "office_door": (4.0, 9.5, FLOOR2, "office"),
    "office_desk": (5.5, 7.0, FLOOR2, "office"),
    "bath_up": (1.5, 6.5, FLOOR2, "upstairs bathroom"),
    "balcony": (1.5, 3.5, FLOOR2, "balcony"),
    "closet": (-6.0, 10.0, FLOOR2, "bedroom"),  # excluded by the simulator
}
EXCLUDED = {"closet"}

EDGES = [
    ("hall_door", "hall_inner"), ("hall_inner", "corridor_south"), ("hall_inner", "living_east"),
    ("hall_inner", "kitchen_door"), ("corridor_south", "corridor_mid"), ("corridor_mid", "corridor_north"),
    ("corridor_south", "living_east"), ("corridor_south", "kitchen_door"), ("living_east", "living_west"),
    ("living_east", "living_north"), ("living_west", "living_north"), ("living_north", "corridor_mid"),
    ("kitchen_door", "kitchen_counter"), ("kitchen_door", "kitchen_island"), ("kitchen_counter", "kitchen_island"),
    ("kitchen_island", "dining_south"), ("corridor_mid", "kitchen_island"), ("dining_south", "dining_north"),
    ("dining_south", "corridor_north"), ("corridor_north", "bath_down"), ("corridor_north", "stairs_bottom"),
    ("stairs_bottom", "stairs_mid"), ("stairs_mid", "stairs_top"), ("stairs_top", "landing_north"),
    ("landing_north", "landing_south"), ("landing_south", "bedroom_door"), ("landing_south", "office_door"),
    ("landing_south", "bath_up"), ("bath_up", "balcony"), ("bedroom_door", "bedroom_bed"),
    ("bedroom_door", "bedroom_window"), ("bedroom_bed", "bedroom_window"), ("office_door", "office_desk"),
    ("bedroom_bed", "closet"),
]

# room: [(object name, x, y, z)] -- '#' stands for a space, as in BBoxes.json
OBJECTS = {
    "entrance hall": [("door", 0.0, -1.0, 1.0), ("coat#rack", 1.0, 0.5, 1.5), ("rug", 0.0, 1.2, 0.0), ("mirror", -1.0, 1.5, 1.6)],
    "corridor": [("picture", -0.8, 6.5, 1.7), ("picture", 0.8, 9.5, 1.7), ("plant", 0.7, 11.8, 0.5)],
    "living room": [("sofa", -4.5, 3.0, 0.4), ("coffee#table", -4.2, 4.8, 0.3), ("tv", -6.5, 5.5, 1.2),
                    ("armchair", -2.0, 6.5, 0.4), ("lamp", -6.0, 7.8, 1.4), ("bookshelf", -3.0, 8.8, 1.0)],
    "kitchen": [("fridge", 6.5, 4.0, 1.0), ("counter", 6.2, 6.0, 0.9), ("kettle", 6.3, 6.3, 1.0),
                ("stove", 6.4, 7.6, 0.9), ("sink", 5.0, 3.6, 0.9), ("stool", 3.4, 8.2, 0.5)],
    "dining room": [("dining#table", 4.5, 11.0, 0.7), ("chair", 3.8, 11.6, 0.5), ("chair", 5.2, 10.4, 0.5),
                    ("vase", 4.5, 11.0, 1.0), ("window", 6.5, 12.5, 1.5)],
    "bathroom": [("sink", -3.8, 11.8, 0.9), ("mirror", -3.8, 12.0, 1.6), ("toilet", -2.2, 12.0, 0.4), ("towel", -4.0, 10.3, 1.2)],
    "staircase": [("railing", -0.3, 14.8, 2.4), ("stairs", -1.0, 14.8, 2.2), ("painting", 0.2, 16.8, 4.0)],
    "landing": [("railing", 0.8, 13.5, 4.0), ("window", 2.3, 11.2, 4.6), ("plant", 2.2, 9.0, 3.4)],
    "bedroom": [("bed", -4.8, 8.0, 3.5), ("nightstand", -5.0, 9.2, 3.4), ("lamp", -5.0, 9.2, 3.8),
                ("wardrobe", -2.0, 10.2, 4.0), ("window", -4.0, 4.6, 4.6), ("curtain", -3.0, 4.6, 4.6)],
    "office": [("desk", 6.3, 6.6, 3.7), ("computer", 6.3, 6.8, 4.0), ("office#chair", 5.6, 6.2, 3.5), ("bookshelf", 4.8, 8.4, 4.0)],
    "upstairs bathroom": [("bathtub", 2.4, 6.0, 3.5), ("sink", 0.7, 6.0, 3.9), ("mirror", 0.7, 5.9, 4.6)],
    "balcony": [("plant", 2.3, 2.8, 3.4), ("chair", 0.8, 2.9, 3.5), ("railing", 1.5, 2.5, 4.0)],
}

ROOM_LOOK = {
    "entrance hall": ("a narrow entrance hall with a wooden floor", (181, 140, 96)),
    "corridor": ("a long white corridor with framed pictures", (222, 222, 214)),
    "living room": ("a bright living room with a grey sofa", (120, 160, 200)),
    "kitchen": ("a modern kitchen with white cabinets", (236, 236, 236)),
    "dining room": ("a dining room with a long wooden table", (150, 100, 60)),
    "bathroom": ("a small tiled bathroom", (90, 190, 190)),
    "staircase": ("a carpeted staircase going up", (140, 60, 60)),
    "landing": ("an upstairs landing with a railing", (200, 180, 150)),
    "bedroom": ("a cosy bedroom with a double bed", (190, 150, 200)),
    "office": ("a quiet office with a desk and a computer", (110, 140, 110)),
    "upstairs bathroom": ("a bathroom with a bathtub", (100, 170, 220)),
    "balcony": ("a balcony with plants overlooking the garden", (100, 180, 90)),
}

R2R = [
    dict(path_id=1, heading=0.0, path=["hall_door", "hall_inner", "kitchen_door", "kitchen_counter"], instructions=[
        "Walk forward through the entrance hall and turn right into the kitchen. Stop next to the fridge.",
        "Go straight in, then right into the kitchen and wait by the counter with the kettle.",
        "Enter the house, take the doorway on the right to the kitchen and stop near the fridge and sink.",
    ]),
    dict(path_id=2, heading=1.5708, path=["living_west", "living_north", "corridor_mid", "corridor_north", "stairs_bottom", "stairs_mid", "stairs_top", "landing_north"], instructions=[
        "Leave the living room past the bookshelf, walk down the corridor and go up the stairs. Stop at the top of the stairs on the landing.",
        "Exit the living room into the corridor, follow it to the staircase and climb the stairs. Wait at the railing upstairs.",
        "Walk out of the living room, go along the corridor and up the carpeted stairs to the landing.",
    ]),
    dict(path_id=3, heading=3.1416, path=["corridor_south", "corridor_mid", "corridor_north", "bath_down"], instructions=[
        "Walk down the corridor past the pictures and turn left into the bathroom. Stop in front of the sink.",
        "Go straight along the white corridor to the end and enter the small bathroom on the left.",
        "Follow the corridor to the plant and go left into the tiled bathroom, stop by the mirror.",
    ]),
    dict(path_id=4, heading=0.0, path=["landing_south", "bedroom_door", "bedroom_bed"], instructions=[
        "Turn left into the bedroom and walk to the bed. Stop beside the nightstand with the lamp.",
        "Enter the bedroom on your left and wait next to the double bed.",
        "Go into the bedroom and stop by the bed near the lamp.",
    ]),
    dict(path_id=5, heading=4.7124, path=["kitchen_door", "kitchen_island", "dining_south", "dining_north"], instructions=[
        "Walk through the kitchen past the island and into the dining room. Stop at the far end of the table near the window.",
        "Go through the kitchen to the dining room and wait by the window behind the wooden table.",
        "Pass the stools at the kitchen island, enter the dining room and stop at the end of the long table.",
    ]),
]

# path_id, heading, path, target (room, object name), instructions
REVERIE = [
    dict(path_id=11, heading=0.0, path=["hall_inner", "kitchen_door", "kitchen_counter"], target=("kitchen", "kettle"), instructions=[
        "Go to the kitchen and bring me the kettle on the counter",
        "Fetch the kettle from the kitchen counter",
    ]),
    dict(path_id=12, heading=3.1416, path=["landing_north", "landing_south", "bedroom_door", "bedroom_bed"], target=("bedroom", "lamp"), instructions=[
        "Turn off the lamp on the nightstand in the upstairs bedroom",
        "Switch off the bedside lamp in the bedroom upstairs",
    ]),
    dict(path_id=13, heading=1.5708, path=["corridor_mid", "corridor_north", "bath_down"], target=("bathroom", "mirror"), instructions=[
        "Clean the mirror in the downstairs bathroom",
        "Wipe the bathroom mirror on the ground floor",
    ]),
]

VISIBLE_RANGE = 4.5


def vp_id(name: str) -> str:
    return f"dh_{name}"


def _object_table():
    """Object ids (unique in the scan), names, rooms and positions."""
    table = []
    for room, objects in OBJECTS.items():
        for name, x, y, z in objects:
            table.append((str(100 + len(table)), name, room, (x, y, z)))
    return table


def build_connectivity() -> list[dict]:
    names = list(PLACES)
    linked = {frozenset(e) for e in EDGES}
    records = []
    for a in names:
        x, y, z, _ = PLACES[a]
        records.append({
            "image_id": vp_id(a),
            "pose": [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1],
            "included": a not in EXCLUDED,
            "visible": [frozenset((a, b)) in linked for b in names],
            "unobstructed": [frozenset((a, b)) in linked for b in names],
            "height": 1.5,
        })
    return records


def _views_of(here, there) -> list[int]:
    """The view indices that show a point: its nearest view and the two beside it."""
    h, e = heading_between(here, there), elevation_between(here, there)
    level, hb = elevation_level(e), heading_bin(h)
    return sorted({12 * level + (hb + d) % 12 for d in (-1, 0, 1)})


def build_bboxes() -> dict:
    bboxes: dict[str, dict] = {}
    table = _object_table()
    for name, (x, y, z, room) in PLACES.items():
        here = (x, y, z)
        entry = {}
        for obj_id, obj_name, obj_room, pos in table:
            if obj_room == room and math.dist(here[:2], pos[:2]) <= VISIBLE_RANGE:
                views = _views_of(here, pos)
                entry[obj_id] = {"name": obj_name, "visible_pos": views, "bbox2d": [[100, 100, 80, 60] for _ in views]}
        bboxes[f"{SCAN}_{vp_id(name)}"] = entry
    return bboxes


def neighbour_views() -> dict[str, dict[int, str]]:
    """For each place, the view index towards each neighbour, with the neighbour's name."""
    out: dict[str, dict[int, str]] = {}
    for a, b in EDGES:
        for src, dst in ((a, b), (b, a)):
            if src in EXCLUDED or dst in EXCLUDED:
                continue
            here, there = PLACES[src][:3], PLACES[dst][:3]
            ix = view_index(heading_between(here, there), elevation_between(here, there))
            out.setdefault(src, {})[ix] = dst
    return out


def build_captions() -> dict:
    captions: dict[str, dict[str, str]] = {}
    for src, views in neighbour_views().items():
        for ix, dst in sorted(views.items()):
            room_src, room_dst = PLACES[src][3], PLACES[dst][3]
            look = ROOM_LOOK[room_dst][0]
            text = look if room_src == room_dst else f"a doorway leading to {look}"
            captions.setdefault(f"{SCAN}_{vp_id(src)}", {})[str(ix)] = text
    return captions


def build_episodes(kind: str) -> list[dict]:
    table = _object_table()
    rows = []
    for spec in (R2R if kind == "r2r" else REVERIE):
        path = [vp_id(n) for n in spec["path"]]
        distance = sum(math.dist(PLACES[a][:3], PLACES[b][:3]) for a, b in zip(spec["path"], spec["path"][1:]))
        row = {"distance": round(distance, 2), "scan": SCAN, "path_id": spec["path_id"], "path": path,
               "heading": spec["heading"], "instructions": spec["instructions"]}
        if kind == "reverie":
            room, obj_name = spec["target"]
            obj_id = next(i for i, n, r, _ in table if r == room and n == obj_name)
            row["objId"] = int(obj_id)
            row["id"] = f"{spec['path_id']}_{obj_id}"
        rows.append(row)
    return rows


def build_files() -> dict[str, object]:
    """Relative path -> JSON content of every demo data file."""
    return {
        f"connectivity/{SCAN}_connectivity.json": build_connectivity(),
        "connectivity/scans.txt": SCAN,
        "R2R/R2R_demo.json": build_episodes("r2r"),
        "REVERIE/REVERIE_demo.json": build_episodes("reverie"),
        "REVERIE/BBoxes.json": build_bboxes(),
        "captions.json": build_captions(),
    }


def render_file(content) -> str:
    return content + "\n" if isinstance(content, str) else json.dumps(content, indent=1) + "\n"


def write_images(root: Path) -> int:
    """Small generated JPEGs, one per view that shows a neighbour (needs Pillow)."""
    from PIL import Image, ImageDraw

    table = _object_table()
    count = 0
    for src, views in neighbour_views().items():
        for ix, dst in views.items():
            room = PLACES[dst][3]
            img = Image.new("RGB", (96, 72), ROOM_LOOK[room][1])
            draw = ImageDraw.Draw(img)
            draw.rectangle([30, 20, 66, 70], outline=(40, 40, 40), width=2)  # the doorway/opening ahead
            visible = [n for _, n, r, _ in table if r in (room, PLACES[src][3])]
            for k, name in enumerate(sorted(set(visible))[:4]):
                draw.text((2, 2 + 12 * k), name.replace("#", " "), fill=(0, 0, 0))
            out = root / "images" / SCAN / vp_id(src) / f"{ix}.jpg"
            out.parent.mkdir(parents=True, exist_ok=True)
            img.save(out, quality=70)
            count += 1
    return count


def main(argv: list[str] | None = None) -> int:
    root = Path(argv[0]) if argv else Path(__file__).resolve().parent / "demo"
    for rel, content in build_files().items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(render_file(content))
    print(f"wrote {len(build_files())} files and {write_images(root)} images under {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
