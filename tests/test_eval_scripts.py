"""Every script in eval/ runs at its smallest setting, so a refactor that breaks one
fails here rather than the next time someone wants its figures. Each check reads
what the script prints, not only its exit status. (grammar_numerics.py,
navigator.py, ship_navigator.py and stop_openings.py have tests of their own.)"""

from __future__ import annotations

import json
import re
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mapgpt_local.cli import main
from tests.conftest import require

REPO = Path(__file__).resolve().parents[1]
EVAL = REPO / "eval"
COVERED_ELSEWHERE = {"grammar_numerics.py", "navigator.py", "ship_navigator.py", "stop_openings.py"}


def script(name: str, *args, timeout: int = 600, env: dict | None = None) -> str:
    done = subprocess.run([sys.executable, str(EVAL / name), *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})
    assert done.returncode == 0, f"{name} exited {done.returncode}:\n{done.stderr[-3000:]}"
    return done.stdout


def last_json(out: str) -> dict:
    return json.loads([line for line in out.splitlines() if line.startswith("{")][-1])


def test_every_eval_script_has_a_check():
    checked = {name for name in globals() if name.startswith("test_")}
    for path in sorted(EVAL.glob("*.py")) + sorted(EVAL.glob("*.sh")):
        if path.name in COVERED_ELSEWHERE:
            continue
        stem = path.stem.replace("-", "_")
        assert any(stem in name for name in checked), f"eval/{path.name} has no check in {Path(__file__).name}"


def test_bench_sim(real_data):
    figures = last_json(script("bench_sim.py", "--data-dir", real_data.root))
    assert figures["sr"] == 100.0 and figures["episodes"] > 2000


def test_bench_views():
    require("PIL", extra="views")
    figures = last_json(script("bench_views.py", "--viewpoints", "1", "--workers", "1"))
    assert figures["views"] == 36 and figures["views_per_s"] > 0


@pytest.mark.llama
def test_bench_decoding():
    require("llama_cpp", extra="llama")
    figures = last_json(script("bench_decoding.py", "--prompts", "2", "--episodes", "1", "--thought-chars", "40",
                               "--planning-chars", "20", "--free-tokens", "16"))
    assert figures["backend"] == "llama-cpp" and figures["constrained_tps"] > 0 and figures["parse_failures"] == 0


@pytest.mark.llama
def test_bench_parallel():
    require("llama_cpp", extra="llama")
    out = script("bench_parallel.py", "--episodes", "2", "--levels", "1,2", "--thought-chars", "40",
                 "--planning-chars", "20", "--max-actions", "1")
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert [r["parallel"] for r in rows] == [1, 2] and all(r["same_answers_as_sequential"] for r in rows)


@pytest.mark.llama
def test_bench_batch_cost():
    require("llama_cpp", extra="llama")
    out = script("bench_batch_cost.py", "--position", "64", "--repeats", "1", "--sequences", "2")
    assert "next token of 8 sequence(s) in one decode" in out and "prompt rate in 256-token batches" in out
    assert "no adapter, next tokens of 2 sequences" in out and "LoRA adapter.gguf, next tokens of 2" in out


@pytest.mark.llama
def test_bench_shared_cores():
    require("llama_cpp", extra="llama")
    figures = last_json(script("bench_shared_cores.py", "--limit", "1", "--hogs", "1", "--", "--max-actions", "1",
                               "--thought-chars", "40", "--planning-chars", "20"))
    assert figures["alone"] > 0 and figures["shared, --threads 1"] > 0


@pytest.mark.hf
def test_bench_train():
    require("torch", "transformers", "peft", "gguf", extra="train")
    figures = last_json(script("bench_train.py", "--steps", "1", "--batch", "1", "--precisions", "float32",
                               "--gradients", "prompt,answer", "--threads", "2"))
    assert figures["float32"]["samples_per_hour"] > 0 and isinstance(figures["native_bfloat16"], bool)
    # the same first batch from the same adapter: the same loss by either gradient
    answer_only = figures["float32, answer only"]
    assert answer_only["samples_per_hour"] > 0
    assert answer_only["losses"][0] == pytest.approx(figures["float32"]["losses"][0], abs=2e-4)


@pytest.mark.llama
def test_bench_vision():
    require("llama_cpp", "gguf", extra="llama")
    figures = last_json(script("bench_vision.py", "--prompts", "1"))
    assert figures["llguidance_tps"] > 0 and figures["gbnf_tps"] > 0


@pytest.mark.llama
def test_constraint_study(tmp_path):
    require("llama_cpp", extra="llama")
    page = tmp_path / "study.md"
    script("constraint_study.py", "--episodes", "1", "--temperatures", "0", "--output", page,
           "--runs-dir", tmp_path / "runs", "--", "--max-actions", "1", "--thought-chars", "40")
    text = page.read_text()
    assert "| text, llguidance, T=0 | 1 |" in text and "| json, no grammar, T=0 | 1 |" in text


@pytest.mark.llama
def test_paper_tables(real_data, tmp_path):
    require("llama_cpp", extra="llama")
    page = tmp_path / "tables.md"
    script("paper_tables.py", "--data-dir", real_data.root, "--tasks", "r2r", "--limit", "1", "--output", page,
           "--runs-dir", tmp_path / "runs", "--", "--max-actions", "1", "--thought-chars", "40",
           "--planning-chars", "20")
    text = page.read_text()
    assert "R2R" in text and "oracle" in text and "47.7" in text  # the paper's SR beside the local rows


def test_probe_choices(tmp_path):
    data = tmp_path / "rows"
    assert main(["make-data", "--backend", "rule", "--holdout-scans", "0", "--output", str(data), "--quiet",
                 "--limit", "6", "--variants", "map"]) == 0
    (data / "heldout.jsonl").write_text((data / "train.jsonl").read_text())  # the demo has one scan to hold out
    page = tmp_path / "probe.md"
    script("probe_choices.py", "--data", data, data, "--epochs", "1,3", "--words", "instruction,clause",
           "--output", page)
    rows = re.findall(r"^\| `[^`]+` \| (\w+) \| \d+ \| (\d+) \| [\d.]+ \| [\d.]+ \[[\d.]+, [\d.]+\] \|$",
                      page.read_text(), re.M)
    assert rows == [("instruction", "1"), ("instruction", "3"), ("clause", "1"), ("clause", "3")] * 2
    other = tmp_path / "other"
    other.mkdir()
    (other / "train.jsonl").write_text((data / "train.jsonl").read_text())
    (other / "heldout.jsonl").write_text((data / "train.jsonl").read_text().split("\n", 1)[1])
    done = subprocess.run([sys.executable, str(EVAL / "probe_choices.py"), "--data", data, other, "--epochs", "1"],
                          capture_output=True, text=True)
    assert done.returncode != 0 and f"{other}: other states than {data}" in done.stderr


def test_build_llama_server(tmp_path):
    require("llama_cpp", extra="llama")
    done = subprocess.run(["bash", str(EVAL / "build_llama_server.sh")], cwd=REPO, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "CONFIGURE_ONLY": "1", "OUT": str(tmp_path / "bin")})
    assert done.returncode == 0, done.stderr[-2000:]
    assert "configured: llama-server" in done.stdout


def _load_stop_cues():
    import importlib.util

    sys.path.insert(0, str(EVAL))  # it reads eval/navigator.py beside it
    spec = importlib.util.spec_from_file_location("stop_cues_script", EVAL / "stop_cues.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stop_cues(tmp_path):
    data = tmp_path / "rows"
    assert main(["make-data", "--holdout-scans", "0", "--output", str(data), "--quiet", "--limit", "12",
                 "--variants", "map", "--detour", "0.3", "--seed", "1"]) == 0
    rows = [json.loads(line) for line in (data / "train.jsonl").read_text().splitlines()]
    offering = [r for r in rows if "'A. stop'" in r["messages"][-1]["content"]]
    stops = [r for r in offering if r["target"].rstrip().endswith("Action: A")]
    assert offering and stops

    stop_cues = _load_stop_cues()
    cues = stop_cues.stop_cues(rows)
    assert sum(o for o, _ in cues.values()) == len(offering)
    assert sum(s for _, s in cues.values()) == len(stops)
    assert all(s == 0 for (before, _), (_, s) in cues.items() if before == "detour")  # the expert never stops after a detour
    # the expert's own states: its plan names the stop one move before the goal, and there it stops
    assert cues[("expert", True)][1] > 0

    page = tmp_path / "cues.md"
    script("stop_cues.py", data, "--output", page)
    text = page.read_text()
    assert f"| all | | {len(offering)} | {len(stops)} |" in text


def test_stop_cues_reads_the_plan_and_refuses_a_gap():
    stop_cues = _load_stop_cues()
    user = ("Instruction: go\nPrevious Planning:\ngo forward to Place 3, then 'stop at the destination'.\n"
            "Action options (step 2): ['A. stop', 'B. go forward to Place 4: <a hall>']")
    assert stop_cues.plan_names_stop(user)
    assert not stop_cues.plan_names_stop(user.replace("stop at the destination", "walk past the sofa"))
    with pytest.raises(ValueError, match="Previous Planning"):
        stop_cues.previous_planning("Action options (step 0): ['A. stop']")
    rows = [{"id": "e-0", "episode": "e", "variant": "map", "step": 0, "executed": "expert"},
            {"id": "e-2", "episode": "e", "variant": "map", "step": 2, "executed": "student"}]
    with pytest.raises(stop_cues.MapGPTError, match="e-2.*step 1"):
        stop_cues.steps_before(rows)
