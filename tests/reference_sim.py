"""An independent re-implementation of what the reference does, for fidelity tests.

Written from a reading of MatterSim (``src/lib/MatterSim.cpp``: ``setHeadingElevation``,
``makeAction``, ``populateNavigable``) and MapGPT (``vln/env.py`` ``make_candidate``,
``vln/gpt_agent.py`` ``make_equiv_action``, ``GPT/one_stage_prompt_manager.py``
``get_action_concept``), as a state machine stepped the way the reference steps it:
the candidate sweep turns a second simulator through views 0..35 one action at a
time, and a move turns the agent up/down and right until it faces the candidate's
view. It shares no code with ``mapgpt_local.sim`` on purpose.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

HEADING_COUNT = 12
HEADING_INCREMENT = math.pi * 2.0 / HEADING_COUNT
ELEVATION_INCREMENT = math.pi / 6.0
WIDTH, HEIGHT, VFOV = 640, 480, math.radians(60)


class ScanGraph:
    def __init__(self, connectivity_file: Path):
        records = json.loads(Path(connectivity_file).read_text())
        self.ids = [r["image_id"] for r in records]
        self.index = {vp: i for i, vp in enumerate(self.ids)}
        # glm reads the pose as float and takes the translation column
        self.pos = [np.array([r["pose"][3], r["pose"][7], r["pose"][11]], dtype=np.float32) for r in records]
        self.included = [bool(r["included"]) for r in records]
        self.unobstructed = [list(map(bool, r["unobstructed"])) for r in records]

    def adjacent(self, ix: int) -> list[int]:
        return [i for i in range(len(self.ids)) if i != ix and self.unobstructed[ix][i] and self.included[i]]


class Simulator:
    """One MatterSim simulator with discretised views and restricted navigation."""

    def __init__(self, graph: ScanGraph):
        self.g = graph
        self.heading = self.elevation = 0.0
        self.view_index = 0
        self.location = None  # graph index
        self.navigable: list[dict] = []

    def _set_heading_elevation(self, heading: float, elevation: float) -> None:
        h = math.fmod(heading, math.pi * 2.0)
        while h < 0.0:
            h += math.pi * 2.0
        q = h / HEADING_INCREMENT
        step = int(math.floor(q + 0.5))  # std::lround on a non-negative value
        if step == HEADING_COUNT:
            step = 0
        self.heading = step * HEADING_INCREMENT
        if elevation < -ELEVATION_INCREMENT / 2.0:
            self.elevation, self.view_index = -ELEVATION_INCREMENT, step
        elif elevation > ELEVATION_INCREMENT / 2.0:
            self.elevation, self.view_index = ELEVATION_INCREMENT, step + 2 * HEADING_COUNT
        else:
            self.elevation, self.view_index = 0.0, step + HEADING_COUNT

    def _populate(self) -> None:
        here = self.location
        adjusted = math.pi / 2.0 - self.heading
        cam = np.array([math.cos(adjusted), math.sin(adjusted), 0.0], dtype=np.float32)
        cos_half_hfov = math.cos(VFOV * WIDTH / HEIGHT / 2.0)
        found = [{"ix": here, "rel_heading": 0.0, "rel_elevation": 0.0}]
        for i in self.g.adjacent(here):
            t = self.g.pos[i] - self.g.pos[here]
            tar_z = float(t[2])
            t = np.array([t[0], t[1], 0.0], dtype=np.float32)
            length = np.float32(np.sqrt(np.float32(t[0] * t[0] + t[1] * t[1])))
            rel_elevation = math.atan2(tar_z, float(length)) - self.elevation
            normed = t / length
            cos_angle = float(np.float32(normed[0] * cam[0] + normed[1] * cam[1]))
            if cos_angle >= cos_half_hfov:
                cross = np.float32(t[0] * cam[1] - t[1] * cam[0])
                dot = np.float32(t[0] * cam[0] + t[1] * cam[1])
                found.append({"ix": i, "rel_heading": math.atan2(float(cross), float(dot)),
                              "rel_elevation": rel_elevation})
        found.sort(key=lambda v: math.sqrt(v["rel_heading"] ** 2 + v["rel_elevation"] ** 2))
        self.navigable = found

    def new_episode(self, viewpoint: str, heading: float, elevation: float) -> None:
        self._set_heading_elevation(heading, elevation)
        self.location = self.g.index[viewpoint]
        self._populate()

    def make_action(self, index: int, heading: float, elevation: float) -> None:
        self.location = self.navigable[index]["ix"]
        h = HEADING_INCREMENT if heading > 0 else -HEADING_INCREMENT if heading < 0 else 0.0
        e = ELEVATION_INCREMENT if elevation > 0 else -ELEVATION_INCREMENT if elevation < 0 else 0.0
        self._set_heading_elevation(self.heading + h, self.elevation + e)
        self._populate()

    @property
    def viewpoint(self) -> str:
        return self.g.ids[self.location]


def make_candidates(graph: ScanGraph, viewpoint: str) -> list[dict]:
    """MapGPT's ``make_candidate``: sweep a scratch simulator through the 36 views."""
    sim = Simulator(graph)
    adj: dict[str, dict] = {}
    for ix in range(36):
        if ix == 0:
            sim.new_episode(viewpoint, 0.0, math.radians(-30))
        elif ix % 12 == 0:
            sim.make_action(0, 1.0, 1.0)
        else:
            sim.make_action(0, 1.0, 0.0)
        assert sim.view_index == ix
        for j, loc in enumerate(sim.navigable[1:]):
            distance = math.sqrt(loc["rel_heading"] ** 2 + loc["rel_elevation"] ** 2)
            vp = graph.ids[loc["ix"]]
            if vp not in adj or distance < adj[vp]["distance"]:
                adj[vp] = {"viewpointId": vp, "pointId": ix, "idx": j + 1, "distance": distance,
                           "absolute_heading": sim.heading, "absolute_elevation": sim.elevation}
    return list(adj.values())


def action_concept(rel_heading: float, rel_elevation: float) -> str:
    if rel_elevation > 0:
        return "go up"
    if rel_elevation < 0:
        return "go down"
    if rel_heading < 0:
        if rel_heading >= -math.pi / 2:
            return "turn left"
        if -math.pi * 3 / 2 < rel_heading < -math.pi / 2:
            return "turn around"
        return "turn right"
    if rel_heading > 0:
        if rel_heading <= math.pi / 2:
            return "turn right"
        if math.pi / 2 < rel_heading < math.pi * 3 / 2:
            return "turn around"
        return "turn left"
    return "go forward"


class ReferenceAgent:
    """The agent's simulator plus MapGPT's turning before each move."""

    def __init__(self, graph: ScanGraph, start: str, heading: float):
        self.g = graph
        self.sim = Simulator(graph)
        self.sim.new_episode(start, heading, 0.0)

    def options(self) -> list[dict]:
        cands = make_candidates(self.g, self.sim.viewpoint)
        for c in cands:
            c["direction"] = action_concept(c["absolute_heading"] - self.sim.heading, c["absolute_elevation"] - 0)
        return cands

    def move_to(self, viewpoint: str) -> None:
        cand = next(c for c in make_candidates(self.g, self.sim.viewpoint) if c["viewpointId"] == viewpoint)
        src_level, trg_level = self.sim.view_index // 12, cand["pointId"] // 12
        while src_level < trg_level:
            self.sim.make_action(0, 0, 1)
            src_level += 1
        while src_level > trg_level:
            self.sim.make_action(0, 0, -1)
            src_level -= 1
        while self.sim.view_index != cand["pointId"]:
            self.sim.make_action(0, 1, 0)
        assert self.sim.navigable[cand["idx"]]["ix"] == self.g.index[viewpoint]
        self.sim.make_action(cand["idx"], 0, 0)
