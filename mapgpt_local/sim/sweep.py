"""Which neighbours the agent is offered, in which order, and from which view.

The reference (MapGPT on MatterSim with discretised views, a 640x480 camera and a
60-degree vertical field of view) finds a place's candidates by sweeping the 36
views 0..35. A view lists the neighbours whose bearing lies within half the
horizontal field of view (40 degrees; elevation is not checked) of the view's
heading, nearest to the view centre first (angular distance
``sqrt(rel_heading**2 + rel_elevation**2)``). A neighbour keeps the position of its
first sighting and takes the view where it is nearest to the centre (the first such
view on a tie): that view's image, heading and elevation describe it. The order is
therefore a property of the place, not of the agent's heading.

MatterSim does this arithmetic on single-precision positions (glm ``vec3``); so
does this module, so that neighbours at the edge of a view fall the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import ELEVATION_LEVELS, HEADING_BINS, view_elevation, view_heading

IMAGE_WIDTH, IMAGE_HEIGHT = 640, 480
VFOV = math.radians(60)
COS_HALF_HFOV = math.cos(VFOV * IMAGE_WIDTH / IMAGE_HEIGHT / 2.0)


@dataclass(frozen=True)
class Sighting:
    """A neighbour as the sweep found it: ``view_index`` is the view nearest to it,
    ``angular_distance`` its distance from that view's centre (radians)."""

    viewpoint: str
    view_index: int
    angular_distance: float


def visible_in_view(here: tuple[float, float, float], neighbours: dict[str, tuple[float, float, float]],
                    view: int) -> list[tuple[str, float]]:
    """``(viewpoint, angular distance from the view centre)`` of the neighbours within
    the view's horizontal field of view, nearest to the centre first."""
    heading, elevation = view_heading(view), view_elevation(view)
    adjusted = math.pi / 2.0 - heading
    cam_x, cam_y = np.float32(math.cos(adjusted)), np.float32(math.sin(adjusted))
    origin = np.asarray(here, dtype=np.float32)
    seen = []
    for vp, pos in neighbours.items():
        dx, dy, dz = np.asarray(pos, dtype=np.float32) - origin
        horizontal = np.sqrt(dx * dx + dy * dy)
        if horizontal == 0:
            continue  # straight above or below: no bearing, never inside a view
        rel_elevation = math.atan2(float(dz), float(horizontal)) - elevation
        if float((dx / horizontal) * cam_x + (dy / horizontal) * cam_y) < COS_HALF_HFOV:
            continue
        rel_heading = math.atan2(float(dx * cam_y - dy * cam_x), float(dx * cam_x + dy * cam_y))
        seen.append((vp, math.sqrt(rel_heading ** 2 + rel_elevation ** 2)))
    seen.sort(key=lambda item: item[1])
    return seen


def sweep_candidates(here: tuple[float, float, float],
                     neighbours: dict[str, tuple[float, float, float]]) -> list[Sighting]:
    """Every neighbour seen from some view, in the reference's order, with its view."""
    best: dict[str, Sighting] = {}
    for view in range(HEADING_BINS * ELEVATION_LEVELS):
        for vp, distance in visible_in_view(here, neighbours, view):
            if vp not in best or distance < best[vp].angular_distance:
                best[vp] = Sighting(vp, view, distance)  # dict keeps the first sighting's position
    return list(best.values())
