"""Our simulator and options against an independent emulation of the reference
(``tests/reference_sim.py``) at every step of real R2R val-unseen paths."""

from __future__ import annotations

import functools

import pytest

from mapgpt_local.data import load_episodes
from mapgpt_local.mapgpt.render import neighbour_direction
from mapgpt_local.sim import NavEnv
from tests import reference_sim

pytestmark = pytest.mark.realdata

N_PATHS = 783  # every distinct path of R2R val-unseen


def test_candidates_directions_and_headings_match_the_reference(real_data, capsys):
    episodes = load_episodes(real_data, "r2r", "val_unseen")
    one_per_path = list({ep.path_id: ep for ep in episodes}.values())[:N_PATHS]
    assert len(one_per_path) == N_PATHS
    env = NavEnv(real_data.graphs)
    graphs = functools.lru_cache(maxsize=None)(
        lambda scan: reference_sim.ScanGraph(real_data.root / "connectivity" / f"{scan}_connectivity.json"))

    steps = options = forward = 0
    mismatches = []
    for ep in one_per_path:
        ref = reference_sim.ReferenceAgent(graphs(ep.scan), ep.start, ep.heading)
        obs = env.reset(ep)
        for t, nxt in enumerate(list(ep.path[1:]) + [None]):
            expected = ref.options()
            got = [(n.viewpoint, n.view_index, neighbour_direction(obs.state.heading, n).removesuffix(" to"))
                   for n in obs.neighbours]
            want = [(c["viewpointId"], c["pointId"], c["direction"]) for c in expected]
            if got != want:
                mismatches.append((ep.id, t, got, want))
            if (obs.state.heading, obs.state.elevation) != (ref.sim.heading, ref.sim.elevation):
                mismatches.append((ep.id, t, "heading", obs.state.heading, ref.sim.heading))
            steps += 1
            options += len(want)
            forward += sum(d == "go forward" for _, _, d in want)
            if nxt is None:
                break
            obs, *_ = env.step(nxt)
            ref.move_to(nxt)
        recorded = [(h, e) for _, h, e in env.trajectory]
        assert recorded[-1] == (ref.sim.heading, ref.sim.elevation)

    with capsys.disabled():
        print(f"\nreference fidelity: {N_PATHS} paths, {steps} steps, {options} options, "
              f"'go forward' {100 * forward / options:.1f}% of options, {len(mismatches)} mismatching steps")
    assert not mismatches, mismatches[:3]
    assert forward > 0
