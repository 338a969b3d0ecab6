"""--parallel N: episodes in flight give the same results as one at a time."""

from __future__ import annotations

import json

import pytest

from mapgpt_local.cli import main
from tests.conftest import require


def run_cli(*args):
    return main([*map(str, args)])


def untimed_logs(run):
    logs = {}
    for path in (run / "episodes").glob("*.json"):
        log = json.loads(path.read_text())
        # what a step cost (time, prompt positions served from a cache) is not part of its result
        logs[path.name] = [{k: v for k, v in step.items() if k not in ("seconds", "cached_tokens")}
                           for step in log["steps"]]
    return logs


def same_results(a, b):
    assert (a / "submission.json").read_text() == (b / "submission.json").read_text()
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    for key in set(ma) - {"wall_seconds", "seconds_per_step", "cached_prompt_share"}:
        assert ma[key] == pytest.approx(mb[key]), key
    assert untimed_logs(a) == untimed_logs(b)


@pytest.mark.parametrize("agent", [["--backend", "rule"], ["--agent", "random"]])
def test_parallel_equals_sequential_on_the_demo(tmp_path, agent):
    assert run_cli("run", *agent, "--output", tmp_path / "seq", "--quiet") == 0
    assert run_cli("run", *agent, "--parallel", "4", "--output", tmp_path / "par", "--quiet") == 0
    same_results(tmp_path / "seq", tmp_path / "par")
    # the preds lines arrive in finishing order; the submission keeps the selection's order
    ids = [json.loads(l)["instr_id"] for l in (tmp_path / "par" / "preds.jsonl").read_text().splitlines()]
    assert sorted(ids) == sorted(r["instr_id"] for r in json.loads((tmp_path / "seq" / "submission.json").read_text()))


def test_parallel_equals_sequential_on_20_real_episodes(real_data, tmp_path):
    base = ["run", "--dataset", "r2r", "--data-dir", real_data.root, "--backend", "rule", "--sample", "20", "--quiet"]
    assert run_cli(*base, "--output", tmp_path / "seq") == 0
    assert run_cli(*base, "--parallel", "8", "--output", tmp_path / "par") == 0
    same_results(tmp_path / "seq", tmp_path / "par")


def test_a_resume_may_change_the_number_in_flight(tmp_path):
    out = tmp_path / "run"
    assert run_cli("run", "--backend", "rule", "--limit", "6", "--output", out, "--quiet") == 0
    lines = (out / "preds.jsonl").read_text().splitlines(keepends=True)
    (out / "preds.jsonl").write_text("".join(lines[:2]))
    assert run_cli("run", "--backend", "rule", "--limit", "6", "--parallel", "3", "--output", out, "--quiet") == 0
    assert len((out / "preds.jsonl").read_text().splitlines()) == 6


def test_parallel_with_an_ordered_script_is_refused(tmp_path, capsys):
    script = tmp_path / "s.json"
    script.write_text(json.dumps(["Action: A"]))
    assert run_cli("run", "--backend", "scripted", "--script", script, "--parallel", "2",
                   "--output", tmp_path / "r", "--quiet") == 2
    assert "keyed by episode id" in capsys.readouterr().err


@pytest.mark.llama
@pytest.mark.parametrize("model", [[], ["--model", "gemma3-270m"]], ids=["default-navigator", "base"])
def test_parallel_llama_cpp_answers_as_sequential(tmp_path, model):
    """The main job's own model (the base with the shipped LoRA) and the base alone:
    with 3 and with 8 episodes in flight (8 sequences generating at once is where
    llama.cpp's K-quant kernels change) every answer is the one-at-a-time answer."""
    require("llama_cpp", extra="llama")
    args = ["run", *model, "--limit", "8", "--max-actions", "2", "--quiet", "--thought-chars", "120",
            "--planning-chars", "40"]
    assert run_cli(*args, "--output", tmp_path / "seq") == 0
    for level in ("3", "8"):
        assert run_cli(*args, "--parallel", level, "--output", tmp_path / f"par{level}") == 0
        same_results(tmp_path / "seq", tmp_path / f"par{level}")


def test_parallel_with_repacked_weights_is_refused(tmp_path, capsys):
    assert run_cli("run", "--parallel", "2", "--weight-layout", "repacked", "--output", tmp_path / "r", "--quiet") == 2
    assert "depend on the episodes in flight" in capsys.readouterr().err


@pytest.mark.llama
def test_parallel_llama_cpp_answers_as_sequential_on_20_real_episodes(real_data, tmp_path):
    require("llama_cpp", extra="llama")
    args = ["run", "--model", "gemma3-270m", "--dataset", "r2r", "--data-dir", real_data.root, "--sample", "20", "--max-actions", "2", "--quiet",
            "--thought-chars", "40", "--planning-chars", "20", "--max-tokens", "48"]
    assert run_cli(*args, "--output", tmp_path / "seq") == 0
    assert run_cli(*args, "--parallel", "8", "--output", tmp_path / "par") == 0
    same_results(tmp_path / "seq", tmp_path / "par")
