"""Matterport3D simulator angle conventions as pure functions.

Heading is measured clockwise from the +y axis, ``heading = atan2(dx, dy)``;
elevation is ``atan2(dz, horizontal distance)``. The 36 discretised views are
``index = 12 * elevation_level + heading_bin`` with elevation levels -30, 0, +30
degrees (levels 0, 1, 2) and heading bins of 30 degrees starting at heading 0.
"""

from __future__ import annotations

import math

HEADING_BINS = 12
ELEVATION_LEVELS = 3
# MatterSim's own expressions, so that headings compare exactly as the reference's do
VIEW_STEP = math.pi * 2.0 / HEADING_BINS
ELEVATION_STEP = math.pi / 6.0


def snap_heading(heading: float) -> float:
    """MatterSim's discretised heading: normalised to [0, 2pi), then rounded (half away
    from zero, as ``std::lround``) to a multiple of 30 degrees, 360 becoming 0."""
    h = math.fmod(heading, 2 * math.pi)
    while h < 0.0:
        h += 2 * math.pi
    step = math.floor(h / VIEW_STEP + 0.5)
    return (0 if step == HEADING_BINS else step) * VIEW_STEP


def normalize_angle(angle: float) -> float:
    """Map an angle to (-pi, pi]."""
    a = math.fmod(angle, 2 * math.pi)
    if a <= -math.pi:
        a += 2 * math.pi
    elif a > math.pi:
        a -= 2 * math.pi
    return a


def heading_between(src: tuple[float, float, float], dst: tuple[float, float, float]) -> float:
    """Absolute heading in [0, 2pi) of the direction src -> dst."""
    h = math.atan2(dst[0] - src[0], dst[1] - src[1])
    return h % (2 * math.pi)


def elevation_between(src: tuple[float, float, float], dst: tuple[float, float, float]) -> float:
    """Elevation of the direction src -> dst, in [-pi/2, pi/2]."""
    horizontal = math.hypot(dst[0] - src[0], dst[1] - src[1])
    return math.atan2(dst[2] - src[2], horizontal)


def heading_bin(heading: float) -> int:
    """The 30-degree heading bin (0..11) whose centre is nearest to ``heading``."""
    return int(round((heading % (2 * math.pi)) / VIEW_STEP)) % HEADING_BINS


def elevation_level(elevation: float) -> int:
    """The elevation level (0: -30, 1: 0, 2: +30 degrees) nearest to ``elevation``."""
    level = int(round(elevation / VIEW_STEP)) + 1
    return min(max(level, 0), ELEVATION_LEVELS - 1)


def view_index(heading: float, elevation: float) -> int:
    """The discretised view (0..35) nearest to an absolute heading and elevation."""
    return HEADING_BINS * elevation_level(elevation) + heading_bin(heading)


def view_heading(index: int) -> float:
    """Absolute heading of the centre of view ``index``."""
    return (index % HEADING_BINS) * VIEW_STEP


def view_elevation(index: int) -> float:
    """Elevation of the centre of view ``index``."""
    return (index // HEADING_BINS - 1) * ELEVATION_STEP
