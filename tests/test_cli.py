import json

import pytest

from mapgpt_local.cli import main
from mapgpt_local.rundir import PREDS


def run_cli(*args):
    return main([*map(str, args)])


def read_rows(out):
    return [json.loads(l) for l in (out / PREDS).read_text().splitlines()]


def test_oracle_run_writes_preds_submission_metrics(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "oracle", "--output", out, "--quiet") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("n", "tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw", "cls", "steps"):
        assert key in metrics
    assert metrics["n"] == 21 and metrics["sr"] == 100
    submission = json.loads((out / "submission.json").read_text())
    assert len(submission) == 21 and set(submission[0]) == {"instr_id", "trajectory"}
    assert len(submission[0]["trajectory"][0]) == 3  # [viewpoint, heading, elevation]
    assert "sr" in capsys.readouterr().out


def test_resume_skips_finished_and_survives_a_cut_line(tmp_path):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "random", "--limit", "3", "--output", out, "--quiet") == 0
    rows = read_rows(out)
    # simulate a kill: drop the last episode and leave a half-written line
    (out / PREDS).write_text("".join(json.dumps(r) + "\n" for r in rows[:2]) + '{"instr_id": "1_2", "scan"')
    assert run_cli("run", "--agent", "random", "--limit", "3", "--output", out, "--quiet") == 0
    again = read_rows(out)
    assert [r["instr_id"] for r in again] == [r["instr_id"] for r in rows]
    assert again[2]["trajectory"] == rows[2]["trajectory"]  # seeded per episode


def test_resume_refuses_other_settings(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "random", "--limit", "2", "--output", out, "--quiet") == 0
    assert run_cli("run", "--agent", "random", "--limit", "2", "--seed", "5", "--output", out, "--quiet") == 2
    assert "other settings (seed: 0 -> 5)" in capsys.readouterr().err


def test_score_round_trip_and_per_episode(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "mapgpt", "--backend", "rule", "--output", out, "--quiet") == 0
    capsys.readouterr()
    per = tmp_path / "per.jsonl"
    assert run_cli("score", out / "submission.json", "--per-episode", per) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("sr", "spl", "ndtw", "ne", "tl", "osr", "cls"):
        assert printed[key] == pytest.approx(metrics[key])
    assert len(per.read_text().splitlines()) == 21


def test_score_rejects_bad_submissions(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"instr_id": "nope_0", "trajectory": [["dh_hall_door", 0, 0]]}]))
    assert run_cli("score", bad) == 2
    assert "unknown instr_id 'nope_0'" in capsys.readouterr().err
    bad.write_text(json.dumps([{"instr_id": "1_0", "trajectory": [["dh_hall_inner", 0, 0]]}]))
    assert run_cli("score", bad) == 2
    assert "must start at dh_hall_door" in capsys.readouterr().err


def test_rule_backend_runs_are_reproducible_and_report_mapgpt_keys(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        assert run_cli("run", "--agent", "mapgpt", "--backend", "rule", "--output", out, "--quiet") == 0
    ma, mb = (json.loads((o / "metrics.json").read_text()) for o in (a, b))
    ma.pop("wall_seconds"), mb.pop("wall_seconds")
    ma.pop("seconds_per_step"), mb.pop("seconds_per_step")
    assert ma == mb
    for key in ("parse_failures", "backtrack_ratio", "correction_rate", "tokens_in_per_step",
                "tokens_out_per_step", "cached_prompt_share"):
        assert key in ma
    assert ma["parse_failures"] == 0 and ma["sr"] > 0


def test_replay_prints_steps(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "mapgpt", "--backend", "rule", "--limit", "1", "--output", out, "--quiet") == 0
    capsys.readouterr()
    assert run_cli("replay", out) == 0
    text = capsys.readouterr().out
    assert "episode 1_0" in text and "=== step 0 at dh_hall_door (heading 0 deg) ===" in text and ">>> " in text
    assert run_cli("replay", out, "zz") == 2


def test_scripted_backend_from_file(tmp_path):
    script = tmp_path / "script.json"
    letters = {"1_0": ["Thought: a\nAction: A", "Thought: b\nAction: B", "Thought: c\nAction: B", "Thought: d\nAction: A"]}
    script.write_text(json.dumps(letters))
    out = tmp_path / "run"
    assert run_cli("run", "--backend", "scripted", "--script", script, "--limit", "1", "--output", out, "--quiet") == 0
    assert json.loads((out / "metrics.json").read_text())["sr"] == 100


def test_ablation_flags_reach_the_prompt(tmp_path):
    out = tmp_path / "run"
    assert run_cli("run", "--backend", "rule", "--limit", "1", "--no-map", "--no-planning", "--output", out, "--quiet") == 0
    log = json.loads(next((out / "episodes").glob("*.json")).read_text())
    assert "Map:" not in log["steps"][0]["prompt"] and "Previous Planning" not in log["steps"][0]["prompt"]


def test_one_stage_on_demo_images(tmp_path):
    out = tmp_path / "run"
    assert run_cli("run", "--backend", "rule", "--limit", "1", "--system", "one-stage", "--output", out, "--quiet") == 0
    log = json.loads(next((out / "episodes").glob("*.json")).read_text())
    assert log["steps"][0]["images"] and "which is corresponding to Image 1" in log["steps"][0]["prompt"]


def test_clear_errors(tmp_path, capsys):
    assert run_cli("run", "--dataset", "r2r", "--agent", "oracle", "--output", tmp_path / "x") == 2
    assert "embedded demo only has split 'demo'" in capsys.readouterr().err
    assert run_cli("run", "--backend", "llama-cpp", "--model", "no-such-model", "--output", tmp_path / "y") == 2
    assert "unknown model 'no-such-model'" in capsys.readouterr().err


def test_real_r2r_scripted_episode_reproduces_a_known_trajectory(real_data, tmp_path):
    """Scripted answers that follow the annotated path of a real episode: the
    trajectory is that path and the metrics are the oracle's."""
    from mapgpt_local.data import load_episodes
    from mapgpt_local.llm.simple import ScriptedBackend
    from mapgpt_local.mapgpt import MapGPTAgent, PromptTemplates
    from mapgpt_local.observe import CaptionStore, ObjectIndex, Observer
    from mapgpt_local.runner import run_episode
    from mapgpt_local.sim import NavEnv

    ep = load_episodes(real_data, "r2r", "val_unseen")[0]
    env = NavEnv(real_data.graphs)
    # the letters come from the live observations, so work them out by walking the path
    obs = env.reset(ep)
    letters = []
    for i, nxt in enumerate(ep.path[1:]):
        k = [n.viewpoint for n in obs.neighbours].index(nxt)
        letters.append(chr(ord("A") + k + (1 if i >= 3 else 0)))
        obs, *_ = env.step(nxt)
    letters.append("A")  # stop (offered from step 3 on; this path has >= 3 moves)
    assert len(ep.path) >= 4
    agent = MapGPTAgent(ScriptedBackend([f"Thought: t\nDistance: d\nNew Planning: p\nAction: {l}" for l in letters]),
                        Observer(ObjectIndex(real_data.bboxes), CaptionStore({})), PromptTemplates.load())
    result = run_episode(NavEnv(real_data.graphs), agent, ep)
    assert [t[0] for t in result.trajectory] == list(ep.path)
    assert result.scores["sr"] == 1 and result.scores["ne"] == 0 and result.scores["ndtw"] == pytest.approx(1)
    assert agent.episode_record().figures.parse_failures == 0


def test_a_failing_episode_keeps_the_finished_ones(tmp_path, capsys):
    script = tmp_path / "script.json"
    script.write_text(json.dumps({"1_0": ["Thought: a\nAction: A", "Thought: b\nAction: B", "Thought: c\nAction: B",
                                          "Thought: d\nAction: A"]}))
    out = tmp_path / "run"
    assert run_cli("run", "--backend", "scripted", "--script", script, "--limit", "2", "--output", out, "--quiet") == 2
    assert "no answers for episode '1_1'" in capsys.readouterr().err
    assert [r["instr_id"] for r in read_rows(out)] == ["1_0"]


def test_export_lora_without_its_extra_is_one_line_naming_it(tmp_path, capsys, monkeypatch):
    import importlib.util

    find = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "gguf" else find(name, *a))
    assert run_cli("export-lora", tmp_path, "--output", tmp_path / "x.gguf") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "export-lora needs gguf" in err[0] and "pip install -e '.[train]'" in err[0]
    assert not (tmp_path / "x.gguf").exists()


def test_a_stop_bias_is_refused_where_it_cannot_apply(tmp_path, capsys):
    assert run_cli("run", "--backend", "rule", "--stop-bias", "1.5", "--output", tmp_path / "a", "--quiet") == 2
    assert "--stop-bias cannot apply to --backend rule" in capsys.readouterr().err
    assert run_cli("run", "--stop-bias", "1.5", "--response-format", "json", "--output", tmp_path / "b", "--quiet") == 2
    assert "--stop-bias reads the text answer's 'Thought:' line" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
