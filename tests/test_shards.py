"""--shard I/K and merge: an episode's result does not depend on its shard, and the
merged run equals a single run."""

from __future__ import annotations

import json

import pytest

from mapgpt_local.cli import main
from mapgpt_local.data import load_episodes, shard_episodes, shard_of


def run_cli(*args):
    return main([*map(str, args)])


def test_shards_partition_the_episodes_stably(demo):
    episodes = load_episodes(demo, "demo", "demo")
    parts = [shard_episodes(episodes, i, 3) for i in (1, 2, 3)]
    assert sorted(e.id for p in parts for e in p) == sorted(e.id for e in episodes)
    assert all(parts)
    # by id alone: the same shard whatever else is selected
    assert [e.id for e in shard_episodes(episodes[5:], 2, 3)] == [e.id for e in parts[1] if e in episodes[5:]]
    assert (shard_of("1_0", 3), shard_of("4057_2", 7)) == (2, 7)  # pinned: a hash of the id, no process state


def _merge_and_compare(tmp_path, base, k=3):
    whole = tmp_path / "whole"
    assert run_cli(*base, "--output", whole, "--quiet") == 0
    dirs = [tmp_path / f"s{i}" for i in range(1, k + 1)]
    for i, d in enumerate(dirs, 1):
        assert run_cli(*base, "--shard", f"{i}/{k}", "--output", d, "--quiet") == 0
    merged = tmp_path / "merged"
    assert run_cli("merge", *dirs, "--output", merged) == 0
    a = json.loads((whole / "metrics.json").read_text())
    b = json.loads((merged / "metrics.json").read_text())
    for key in set(a) - {"wall_seconds", "seconds_per_step"}:  # timings differ run to run
        assert b[key] == pytest.approx(a[key]), key
    assert (merged / "submission.json").read_text() == (whole / "submission.json").read_text()
    return whole, merged, dirs


def test_merge_equals_a_single_run_on_the_demo_with_mapgpt(tmp_path):
    whole, merged, _ = _merge_and_compare(tmp_path, ["run", "--backend", "rule"])
    def untimed(path):
        log = json.loads(path.read_text())
        return [{k: v for k, v in step.items() if k != "seconds"} for step in log["steps"]]

    logs = sorted((whole / "episodes").glob("*.json"))
    assert len(logs) == 21
    for log in logs:
        assert untimed(merged / "episodes" / log.name) == untimed(log)


def test_merge_equals_a_single_run_with_the_oracle_on_all_of_val_unseen(real_data, tmp_path):
    _merge_and_compare(tmp_path, ["run", "--dataset", "r2r", "--split", "val_unseen", "--data-dir", real_data.root,
                                  "--agent", "oracle"], k=4)


def test_merge_refuses_mixed_settings_and_duplicates(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert run_cli("run", "--agent", "random", "--shard", "1/2", "--output", a, "--quiet") == 0
    assert run_cli("run", "--agent", "random", "--seed", "3", "--shard", "2/2", "--output", b, "--quiet") == 0
    assert run_cli("merge", a, b, "--output", tmp_path / "m") == 2
    assert "other settings" in capsys.readouterr().err
    assert run_cli("merge", a, a, "--output", tmp_path / "m2") == 2
    assert "is finished in both" in capsys.readouterr().err


def test_merge_reports_missing_shards(tmp_path, capsys):
    a = tmp_path / "a"
    assert run_cli("run", "--agent", "oracle", "--shard", "1/3", "--output", a, "--quiet") == 0
    assert run_cli("merge", a, "--output", tmp_path / "m") == 0
    out = capsys.readouterr().out
    assert "shards 2, 3 of 3 not given" in out
    metrics = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert metrics["shards"] == {"of": 3, "present": [1], "missing": [2, 3]} and metrics["missing"] > 0


def test_bad_shard_flags(capsys):
    for bad in ("0/3", "4/3", "x", "1/0"):
        with pytest.raises(SystemExit):
            main(["run", "--shard", bad])
        assert "argument --shard" in capsys.readouterr().err


def test_a_merged_run_resumes_as_the_single_run_it_stands_for(tmp_path, capsys):
    base = ["run", "--backend", "rule"]
    whole, part, merged = tmp_path / "whole", tmp_path / "s1", tmp_path / "merged"
    assert run_cli(*base, "--output", whole, "--quiet") == 0
    assert run_cli(*base, "--shard", "1/3", "--output", part, "--quiet") == 0
    assert run_cli("merge", part, "--output", merged) == 0
    assert json.loads((merged / "metrics.json").read_text())["missing"] > 0
    # the same command without --shard finishes the episodes the parts lacked
    assert run_cli(*base, "--output", merged, "--quiet") == 0
    assert (merged / "submission.json").read_text() == (whole / "submission.json").read_text()
    # provenance that reads the same on any machine: the part lies outside the repository
    parts = json.loads((merged / "config.json").read_text())["merged_from"]
    assert [(p["path"], p["shard"]) for p in parts] == [("<outside the repository>/s1", "1/3")] and parts[0]["episodes"] > 0
    capsys.readouterr()
    # but not with other settings
    assert run_cli(*base, "--seed", "3", "--output", merged, "--quiet") == 2
    assert "other settings (seed: 0 -> 3)" in capsys.readouterr().err
