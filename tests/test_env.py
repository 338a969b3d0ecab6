import math

import pytest

from mapgpt_local.data.episodes import Episode
from mapgpt_local.errors import DataError, IllegalActionError
from mapgpt_local.sim import GraphStore, NavEnv, Stop
from tests.conftest import write_connectivity

# a plus-shaped graph around "c", one raised neighbour, one excluded viewpoint
POSITIONS = {
    "c": (0, 0, 1.5), "n": (0, 2, 1.5), "e": (3, 0, 1.5), "s": (0, -1, 1.5), "w": (-2, 0, 1.5),
    "up": (0, 4, 3.5), "x": (1, 1, 1.5),
}
EDGES = [("c", "n"), ("c", "e"), ("c", "s"), ("c", "w"), ("n", "up"), ("c", "x")]


@pytest.fixture()
def env(tmp_path):
    write_connectivity(tmp_path, "plus", POSITIONS, EDGES, excluded={"x"})
    return NavEnv(GraphStore(tmp_path / "connectivity"), max_actions=3)


def episode(path, heading=0.0):
    return Episode(id="t_0", task="r2r", scan="plus", path_id="t", instruction="go", path=tuple(path), heading=heading)


def test_excluded_viewpoints_and_their_edges_are_dropped(env):
    graph = env.graphs["plus"]
    assert "x" not in graph
    assert sorted(graph.neighbours("c")) == ["e", "n", "s", "w"]
    assert graph.edge_length("c", "e") == pytest.approx(3.0)


def test_neighbours_relative_geometry_and_order(env):
    obs = env.reset(episode(["c", "n"], heading=math.pi / 2))  # facing +x
    by_vp = {n.viewpoint: n for n in obs.neighbours}
    assert by_vp["e"].rel_heading == pytest.approx(0.0)
    assert by_vp["n"].rel_heading == pytest.approx(-math.pi / 2)
    assert by_vp["s"].rel_heading == pytest.approx(math.pi / 2)
    assert by_vp["w"].rel_heading == pytest.approx(math.pi)  # (-pi, pi]
    assert by_vp["n"].view_index == 12 and by_vp["e"].view_index == 15
    assert by_vp["s"].view_index == 18 and by_vp["w"].view_index == 21
    # ordered by nearest view index, as the reference sweeps views 0..35
    assert [n.viewpoint for n in obs.neighbours] == ["n", "e", "s", "w"]


def test_raised_neighbour_has_positive_elevation_and_upper_view(env):
    env.reset(episode(["c", "n"]))
    obs, *_ = env.step("n")
    up = obs.neighbour("up")
    assert up.elevation == pytest.approx(math.atan2(2, 2))
    assert up.view_index == 24  # heading 0, elevation level +30
    assert obs.state.heading == pytest.approx(0.0)  # faces the direction of travel


def test_step_faces_travel_direction_and_records_trajectory(env):
    env.reset(episode(["c", "e"]))
    obs, reward, terminated, truncated, info = env.step("e")
    assert obs.state.viewpoint == "e" and obs.state.heading == pytest.approx(math.pi / 2)
    assert reward == pytest.approx(3.0) and info["distance_to_goal"] == 0.0
    assert not terminated and not truncated
    _, _, terminated, _, _ = env.step(Stop)
    assert terminated
    assert [t[0] for t in env.trajectory] == ["c", "e"]


def test_illegal_moves_raise(env):
    env.reset(episode(["c", "n"]))
    with pytest.raises(IllegalActionError, match="not a navigable neighbour"):
        env.step("up")
    with pytest.raises(IllegalActionError):
        env.step("x")  # excluded viewpoint
    env.step(Stop)
    with pytest.raises(IllegalActionError, match="after the episode ended"):
        env.step("n")


def test_truncated_after_max_actions(env):
    env.reset(episode(["c", "n"]))
    for vp in ("n", "c"):
        assert env.step(vp)[3] is False
    assert env.step("n")[3] is True  # third move with max_actions=3
    with pytest.raises(IllegalActionError):
        env.step("c")


def test_unknown_scan_and_start(env):
    with pytest.raises(DataError, match="unknown scan 'nope'"):
        env.reset(Episode("a", "r2r", "nope", 1, "go", ("c",), 0.0))
    with pytest.raises(DataError, match="unknown viewpoint 'zz'"):
        env.reset(episode(["zz"]))


def test_geodesic_distances_and_paths(env):
    graph = env.graphs["plus"]
    assert graph.distance("e", "up") == pytest.approx(3 + 2 + math.hypot(2, 2))
    assert graph.shortest_path("w", "up") == ["w", "c", "n", "up"]
    assert graph.distance("up", "e") == graph.distance("e", "up")


def test_a_distance_does_not_depend_on_the_queries_before_it():
    import networkx as nx

    from mapgpt_local.sim.graph import NavGraph

    # summed from a, 0.1 + 0.2 + 0.3 is 0.6000000000000001; from d it is 0.6
    def line():
        g = nx.Graph()
        g.add_weighted_edges_from([("a", "b", 0.1), ("b", "c", 0.2), ("c", "d", 0.3)])
        return NavGraph(scan="line", graph=g, positions={v: (0.0, 0.0, 0.0) for v in "abcd"})

    fresh, from_a, from_d = line(), line(), line()
    from_a.distances_from("a")
    from_d.distances_from("d")
    assert fresh.distance("a", "d") == from_a.distance("a", "d") == from_d.distance("a", "d")
