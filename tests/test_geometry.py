import math

import pytest

from mapgpt_local.sim.geometry import (
    elevation_between,
    heading_between,
    normalize_angle,
    view_elevation,
    view_heading,
    view_index,
)


@pytest.mark.parametrize("dst, expected", [
    ((0, 1, 0), 0.0),             # +y is heading 0
    ((1, 0, 0), math.pi / 2),     # clockwise: +x is 90 degrees
    ((0, -1, 0), math.pi),
    ((-1, 0, 0), 3 * math.pi / 2),
    ((1, 1, 0), math.pi / 4),
])
def test_heading_is_clockwise_from_plus_y(dst, expected):
    assert heading_between((0, 0, 0), dst) == pytest.approx(expected)


def test_elevation_uses_horizontal_distance():
    assert elevation_between((0, 0, 0), (3, 4, 5)) == pytest.approx(math.atan2(5, 5))
    assert elevation_between((0, 0, 1), (0, 2, 1)) == 0.0
    assert elevation_between((0, 0, 1), (0, 2, 0)) < 0


@pytest.mark.parametrize("angle, expected", [
    (0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi),
    (1.5 * math.pi, -0.5 * math.pi), (-1.5 * math.pi, 0.5 * math.pi),
])
def test_normalize_angle_range(angle, expected):
    assert normalize_angle(angle) == pytest.approx(expected)


@pytest.mark.parametrize("heading_deg, elevation_deg, expected", [
    (0, 0, 12), (30, 0, 13), (359, 0, 12), (344, 0, 23), (346, 0, 12), (345.1, 0, 12), (165, 0, 18),
    (0, -30, 0), (0, -80, 0), (90, 30, 27), (90, 80, 27), (330, 14, 23), (330, 16, 35),
])
def test_view_index(heading_deg, elevation_deg, expected):
    assert view_index(math.radians(heading_deg), math.radians(elevation_deg)) == expected


def test_view_centres_round_trip():
    for ix in range(36):
        assert view_index(view_heading(ix), view_elevation(ix)) == ix
