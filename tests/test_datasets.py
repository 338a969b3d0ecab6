import json

import pytest

from mapgpt_local.data import DataDir, load_episodes, sample_episodes
from mapgpt_local.errors import DataError
from tests.conftest import write_connectivity


def test_demo_has_both_tasks_with_conventional_ids(demo):
    episodes = load_episodes(demo, "demo", "demo")
    r2r = [e for e in episodes if e.task == "r2r"]
    reverie = [e for e in episodes if e.task == "reverie"]
    assert len(r2r) == 15 and len(reverie) == 6
    assert r2r[0].id == "1_0" and r2r[2].id == "1_2"
    assert reverie[0].id == f"11_{reverie[0].obj_id}_0"
    for ep in reverie:
        assert ep.goal in ep.goal_viewpoints


def test_demo_house_shape(demo):
    graph = demo.graphs["demohouse01"]
    assert 20 <= len(graph) <= 40
    heights = {round(p[2], 1) for p in graph.positions.values()}
    assert len(heights) >= 3  # two floors and a staircase landing between them
    for ep in load_episodes(demo, "demo", "demo"):
        assert all(graph.has_edge(a, b) for a, b in zip(ep.path, ep.path[1:])), ep.id


def test_demo_files_match_their_builder(demo):
    from mapgpt_local.data.demo_house import build_files, render_file

    for rel, content in build_files().items():
        assert (demo.root / rel).read_text() == render_file(content), rel


def _tiny(tmp_path, entries, name="R2R_val_unseen.json"):
    write_connectivity(tmp_path, "tiny", {"a": (0, 0, 1), "b": (0, 1, 1)}, [("a", "b")])
    (tmp_path / "R2R").mkdir(exist_ok=True)
    (tmp_path / "R2R" / name).write_text(entries if isinstance(entries, str) else json.dumps(entries))
    return DataDir(tmp_path)


GOOD = {"scan": "tiny", "path_id": 7, "path": ["a", "b"], "heading": 0.5, "distance": 1.0, "instructions": ["x", "y"]}


def test_errors_name_the_file_and_entry(tmp_path):
    data = _tiny(tmp_path, [GOOD, {**GOOD, "path_id": 8, "path": ["a", "zz"]}])
    with pytest.raises(DataError, match=r"R2R_val_unseen.json: entry 1 \(path_id 8\): path viewpoint zz is not in the graph"):
        load_episodes(data, "r2r", "val_unseen")


def test_unknown_scan_error(tmp_path):
    data = _tiny(tmp_path, [{**GOOD, "scan": "nope"}])
    with pytest.raises(DataError, match="entry 0 .*unknown scan 'nope'"):
        load_episodes(data, "r2r", "val_unseen")


def test_missing_field_and_malformed_json(tmp_path):
    data = _tiny(tmp_path, [{k: v for k, v in GOOD.items() if k != "heading"}])
    with pytest.raises(DataError, match="entry 0 has no field 'heading'"):
        load_episodes(data, "r2r", "val_unseen")
    data = _tiny(tmp_path, "[{not json")
    with pytest.raises(DataError, match="malformed JSON"):
        load_episodes(data, "r2r", "val_unseen")


def test_missing_split_file(tmp_path):
    data = _tiny(tmp_path, [GOOD])
    with pytest.raises(DataError, match="missing file: .*R2R_train.json"):
        load_episodes(data, "r2r", "train")


def test_comma_joined_splits(tmp_path):
    data = _tiny(tmp_path, [GOOD])
    (tmp_path / "R2R" / "R2R_train.json").write_text(json.dumps([{**GOOD, "path_id": 9}]))
    episodes = load_episodes(data, "r2r", "train,val_unseen")
    assert [e.id for e in episodes] == ["9_0", "9_1", "7_0", "7_1"]
    with pytest.raises(DataError, match="duplicate episode id"):
        load_episodes(data, "r2r", "val_unseen,val_unseen")


def test_sampling_is_deterministic_and_stratified(demo):
    episodes = load_episodes(demo, "demo", "demo")
    a = sample_episodes(episodes, sample=5, seed=3)
    assert a == sample_episodes(episodes, sample=5, seed=3)
    assert a != sample_episodes(episodes, sample=5, seed=4)
    assert len(a) == 5
    per = sample_episodes(episodes, per_scene=4, seed=1)
    assert len(per) == 4 and len({e.scan for e in per}) == 1
    assert sample_episodes(episodes, limit=2) == episodes[:2]
