"""Checks on the real R2R / REVERIE data (see conftest: skipped only where it is absent)."""

import time

import pytest

from mapgpt_local.agents import OracleAgent, ShortestPathAgent
from mapgpt_local.data import load_episodes
from mapgpt_local.metrics import aggregate
from mapgpt_local.runner import run_episode
from mapgpt_local.sim import NavEnv


@pytest.fixture(scope="module")
def r2r(real_data):
    return load_episodes(real_data, "r2r", "val_unseen")


@pytest.fixture(scope="module")
def reverie(real_data):
    return load_episodes(real_data, "reverie", "val_unseen")


def test_split_sizes(r2r, reverie):
    assert len(r2r) == 2349 and len({e.path_id for e in r2r}) == 783 and len({e.scan for e in r2r}) == 11
    assert len(reverie) == 3521 and len({e.scan for e in reverie}) == 10
    assert r2r[0].id.endswith("_0") and reverie[0].id.count("_") == 2


def test_every_path_is_a_chain_of_edges_with_the_annotated_length(real_data):
    import json

    for task, sub in (("r2r", "R2R/R2R_val_unseen.json"), ("reverie", "REVERIE/REVERIE_val_unseen.json")):
        for entry in json.loads((real_data.root / sub).read_text()):
            graph = real_data.graphs[entry["scan"]]
            path = entry["path"]
            assert all(graph.has_edge(a, b) for a, b in zip(path, path[1:])), (task, entry["path_id"])
            assert graph.path_length(path) == pytest.approx(entry["distance"], abs=0.01), (task, entry["path_id"])


def test_oracle_and_shortest_on_r2r_val_unseen(real_data, r2r):
    env = NavEnv(real_data.graphs)
    oracle = aggregate([run_episode(env, OracleAgent(), e).scores for e in r2r])
    assert oracle["n"] == 2349 and oracle["sr"] == 100 and oracle["ne"] == 0 and oracle["osr"] == 100
    assert oracle["ndtw"] == pytest.approx(100)
    assert oracle["spl"] == pytest.approx(99.84, abs=0.005)  # official R2R SPL: ~1% of paths are not shortest
    shortest = aggregate([run_episode(env, ShortestPathAgent(), e).scores for e in r2r])
    assert shortest["sr"] == 100 and shortest["spl"] == pytest.approx(100)


def test_oracle_on_reverie_val_unseen(real_data, reverie):
    env = NavEnv(real_data.graphs)
    oracle = aggregate([run_episode(env, OracleAgent(), e).scores for e in reverie])
    assert oracle["n"] == 3521 and oracle["sr"] == 100 and oracle["osr"] == 100


def test_reverie_goal_viewpoints_come_from_bboxes(real_data, reverie):
    ep = reverie[0]
    for vp in ep.goal_viewpoints:
        assert real_data.bboxes[f"{ep.scan}_{vp}"][ep.obj_id]["visible_pos"]


def test_all_90_scans_load_quickly(real_data):
    scans = real_data.graphs.scans()
    assert len(scans) == 90
    started = time.perf_counter()
    sizes = [len(real_data.graphs[s]) for s in scans]
    biggest = max(scans, key=lambda s: len(real_data.graphs[s]))
    real_data.graphs[biggest].distances_from(real_data.graphs[biggest].viewpoints[0])
    assert min(sizes) > 0
    # loose bound, only to catch an accidental all-pairs blow-up (the benchmark reports real figures)
    assert time.perf_counter() - started < 60


def test_official_definitions_on_a_real_detour(real_data, r2r):
    """SPL / SR / OSR / NE / TL by hand on one real episode with a detour."""
    ep = r2r[0]
    graph = real_data.graphs[ep.scan]
    side = next(n for n in graph.neighbours(ep.start) if n not in ep.path)
    traj = [ep.start, side, ep.start, *ep.path[1:-1]]
    from mapgpt_local.metrics import score_episode

    s = score_episode(graph, ep, traj)
    tl = 2 * graph.edge_length(ep.start, side) + graph.path_length(list(ep.path[:-1]))
    ne = graph.distance(ep.path[-2], ep.goal)
    assert s["tl"] == pytest.approx(tl) and s["ne"] == pytest.approx(ne)
    assert s["sr"] == float(ne < 3)
    shortest = graph.distance(ep.start, ep.goal)
    assert s["spl"] == pytest.approx(s["sr"] * shortest / max(tl, shortest))
    assert s["osr"] == float(min(graph.distance(v, ep.goal) for v in traj) < 3)


def test_the_papers_72_scene_design(real_data):
    """R2R val-seen reuses the training scans: train (61) + val-unseen (11) are the 72 scenes."""
    from mapgpt_local.data import sample_episodes

    pool = load_episodes(real_data, "r2r", "train,val_unseen")
    chosen = sample_episodes(pool, per_scene=3, seed=0)
    scans = {e.scan for e in chosen}
    assert len(chosen) == 216 and len(scans) == 72
    assert all(sum(e.scan == s for e in chosen) == 3 for s in scans)
    unseen = {e.scan for e in load_episodes(real_data, "r2r", "val_unseen")}
    assert len(scans & unseen) == 11 and len(scans - unseen) == 61
    assert [e.id for e in sample_episodes(pool, per_scene=3, seed=0)] == [e.id for e in chosen]


def test_trajectories_record_the_reference_headings(real_data, r2r):
    import math

    env = NavEnv(real_data.graphs)
    step = math.pi * 2.0 / 12
    for ep in r2r[:200]:
        result = run_episode(env, OracleAgent(), ep)
        (_, h0, e0), rest = result.trajectory[0], result.trajectory[1:]
        assert h0 == round(ep.heading % (2 * math.pi) / step) % 12 * step and e0 == 0.0
        for vp, heading, elevation in rest:
            assert heading / step == round(heading / step) and elevation in (-math.pi / 6, 0.0, math.pi / 6)
