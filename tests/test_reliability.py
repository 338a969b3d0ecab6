"""Finished work is never lost or mixed, and every bad input is one clear line
naming the culprit (exit code 2), never a traceback."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from mapgpt_local.cli import main
from mapgpt_local.data import DataDir, demo_data_dir, load_episodes
from mapgpt_local.errors import DataError, MapGPTError
from mapgpt_local.rundir import FAILURES, PREDS, RunDir
from tests.conftest import require, write_connectivity

REPO = Path(__file__).resolve().parents[1]


def run_cli(*args):
    return main([*map(str, args)])


def rows(out):
    return [json.loads(l) for l in (out / PREDS).read_text().splitlines()]


def one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "no error printed"
    assert "Traceback" not in "\n".join(err)
    assert all(n in err[-1] for n in needles), err[-1]


# -- lost or mixed work ------------------------------------------------------

def test_a_resume_appends_without_rewriting(tmp_path):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "random", "--limit", "2", "--output", out, "--quiet") == 0
    before, inode = (out / PREDS).read_bytes(), (out / PREDS).stat().st_ino
    (out / PREDS).write_bytes(before)  # same content, same file
    assert run_cli("run", "--agent", "random", "--limit", "2", "--output", out, "--quiet") == 0
    assert (out / PREDS).read_bytes() == before and (out / PREDS).stat().st_ino == inode


SCRIPT_LIMITED = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # a write past the limit fails (EFBIG) instead of killing us
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1])))
from mapgpt_local.cli import main
sys.exit(main(sys.argv[2:]))
"""


def test_a_full_disk_during_a_resume_loses_no_finished_episode(tmp_path):
    """``ulimit -f``: the resume must drop a cut-short last line, and the rewrite that
    does it fails; the finished episodes must survive (the old in-place rewrite
    destroyed them)."""
    out = tmp_path / "run"
    args = ["run", "--agent", "oracle", "--output", str(out), "--quiet"]
    assert main(args) == 0
    finished = (out / PREDS).read_text()
    (out / PREDS).write_text(finished + '{"instr_id": "1_0", "sc')  # an interrupted append
    limit = len(finished) // 2  # smaller than the file that must be written
    proc = subprocess.run([sys.executable, "-c", SCRIPT_LIMITED, str(limit), *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "could not write" in proc.stderr and "Traceback" not in proc.stderr
    assert (out / PREDS).read_text().startswith(finished)  # untouched: all 21 episodes kept
    assert len(rows_text(finished)) == 21
    assert not list(out.glob(".*.tmp"))  # the failed temporary file is cleaned up
    assert main(args) == 0 and (out / PREDS).read_text() == finished  # and a later resume repairs it


def rows_text(text):
    return [l for l in text.splitlines() if l.strip()]


def test_two_processes_on_one_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    with RunDir(out).lock():
        assert run_cli("run", "--agent", "oracle", "--output", out, "--quiet") == 2
        one_line_error(capsys, str(out), f"process {os.getpid()}")
    assert not (out / PREDS).exists()
    assert run_cli("run", "--agent", "oracle", "--output", out, "--quiet") == 0  # released


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\n"
                               "from mapgpt_local.rundir import RunDir\n"
                               f"with RunDir({str(out)!r}).lock():\n    print('held', flush=True); time.sleep(60)"],
                              cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(MapGPTError, match=f"process {holder.pid}"):
            with RunDir(out).lock():
                pass
    finally:
        holder.kill()
        holder.wait(timeout=30)
    with RunDir(out).lock():
        pass


@pytest.mark.parametrize("changed", [["--n-ctx", "2048"], ["--stop-after", "2"], ["--options-layout", "lines"],
                                     ["--temperature", "0.5"], ["--max-images", "3"], ["--thought-chars", "50"]])
def test_a_resume_refuses_any_changed_setting(tmp_path, capsys, changed):
    out = tmp_path / "run"
    base = ["run", "--backend", "rule", "--limit", "1", "--output", out, "--quiet"]
    assert run_cli(*base) == 0
    capsys.readouterr()
    assert run_cli(*base, *changed) == 2
    key = changed[0].lstrip("-").replace("-", "_")
    one_line_error(capsys, "other settings", key)


@pytest.mark.parametrize("backend", [["--backend", "rule"], ["--backend", "scripted", "--script", "SCRIPT"]])
@pytest.mark.parametrize("option", [["--lora", "FILE"], ["--mmproj", "FILE"], ["--chat-format", "llava-1-5"],
                                    ["--action-scores"], ["--model", "gemma3-270m"]])
def test_a_model_option_a_policy_backend_cannot_use_is_refused(tmp_path, capsys, backend, option):
    """rule and scripted run no model: an adapter, projector, template, option scores
    or model given to them would be silently ignored, so each is refused in one line."""
    (tmp_path / "f.gguf").write_bytes(b"GGUF")
    (tmp_path / "s.json").write_text('["Thought: x\\nDistance: 1\\nNew Planning: y\\nAction: A"]')
    args = [str(tmp_path / "f.gguf") if a == "FILE" else str(tmp_path / "s.json") if a == "SCRIPT" else a
            for a in [*backend, *option]]
    out = tmp_path / "run"
    assert run_cli("run", *args, "--limit", "1", "--output", out, "--quiet") == 2
    one_line_error(capsys, option[0], "cannot apply", backend[1])
    assert not (out / PREDS).exists()


def test_a_resume_refuses_edited_prompt_and_grammar_files(tmp_path, capsys):
    prompts, grammars = tmp_path / "prompts", tmp_path / "grammars"
    shutil.copytree(REPO / "prompts", prompts)
    shutil.copytree(REPO / "grammars", grammars)
    out = tmp_path / "run"
    base = ["run", "--backend", "rule", "--limit", "2", "--prompts", prompts, "--grammars", grammars,
            "--output", out, "--quiet"]
    assert run_cli(*base) == 0
    step = prompts / "step.txt"
    step.write_text("Header of a new prompt\n" + step.read_text())
    assert run_cli(*base) == 2
    one_line_error(capsys, "prompt_files")
    step.write_text(step.read_text().split("\n", 1)[1])
    assert run_cli(*base) == 0
    for folder in (prompts, grammars):  # their documentation is not part of a run
        (folder / "README.md").write_text((folder / "README.md").read_text() + "\nA note.\n")
    assert run_cli(*base) == 0
    (grammars / "answer.regex").write_text((grammars / "answer.regex").read_text() + " ")
    assert run_cli(*base) == 2
    one_line_error(capsys, "grammar_files")


def test_the_identity_has_every_run_option():
    """A new flag joins the run's identity unless it is declared harmless."""
    from mapgpt_local.cli import build_parser
    from mapgpt_local.identity import NOT_IDENTITY, run_identity

    args = build_parser().parse_args(["run", "--backend", "rule"])
    identity = run_identity(args, DataDir(demo_data_dir()), "demo")
    assert set(vars(args)) - NOT_IDENTITY <= set(identity)
    assert {"prompt_files", "grammar_files", "data_files", "bboxes", "model_digest"} <= set(identity)


# -- crashes on bad input ----------------------------------------------------

@pytest.mark.parametrize("flag, value", [
    ("--sample", "-1"), ("--per-scene", "-2"), ("--seed", "-1"), ("--temperature", "-1"), ("--max-actions", "0"),
    ("--thought-chars", "0"), ("--planning-chars", "-5"), ("--limit", "0"), ("--n-ctx", "10"), ("--stop-after", "-1"),
    ("--temperature", "nan"), ("--max-images", "0"), ("--threads", "x"),
])
def test_numeric_flags_are_checked(flag, value, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", flag, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and "Traceback" not in err


def test_bad_bounds_and_grammars_never_reach_llama_cpp(tmp_path):
    from mapgpt_local.decoding.constraint import AnswerConstraint, render_checked_gbnf

    with pytest.raises(MapGPTError, match="thought_chars must be an integer from 1"):
        AnswerConstraint(labels=("A",), thought_chars=0)
    with pytest.raises(MapGPTError, match="planning_chars"):
        AnswerConstraint(labels=("A",), planning_chars=-3)
    require("llguidance", extra="llama")  # it checks every GBNF grammar before llama.cpp sees it
    grammars = tmp_path / "grammars"
    shutil.copytree(REPO / "grammars", grammars)
    (grammars / "answer.gbnf").write_text("root ::= thought\n")  # an undefined rule
    with pytest.raises(MapGPTError, match=r"answer.gbnf: not a valid grammar"):
        render_checked_gbnf(AnswerConstraint(labels=("A", "B")), grammars)


def test_a_broken_or_missing_grammar_file_stops_the_run_before_it_starts(tmp_path, capsys):
    require("llguidance", extra="llama")  # without it no GBNF grammar is used, so none is checked
    grammars = tmp_path / "grammars"
    shutil.copytree(REPO / "grammars", grammars)
    (grammars / "answer.gbnf").write_text('root ::= "Thought: " [ -~]{1,${thought_chars}')
    assert run_cli("run", "--backend", "rule", "--grammars", grammars, "--output", tmp_path / "a", "--quiet") == 2
    one_line_error(capsys, "answer.gbnf")
    (grammars / "answer.gbnf").unlink()
    assert run_cli("run", "--backend", "rule", "--grammars", grammars, "--output", tmp_path / "b", "--quiet") == 2
    one_line_error(capsys, "answer.gbnf is missing")
    assert not (tmp_path / "a" / PREDS).exists()


def _data(tmp_path, entries=None, *, records=None, bboxes=None, reverie=None):
    if records is None:
        write_connectivity(tmp_path, "tiny", {"a": (0, 0, 1), "b": (0, 1, 1), "c": (5, 5, 1)}, [("a", "b")])
    else:
        (tmp_path / "connectivity").mkdir(parents=True, exist_ok=True)
        (tmp_path / "connectivity" / "tiny_connectivity.json").write_text(json.dumps(records))
    good = {"scan": "tiny", "path_id": 7, "path": ["a", "b"], "heading": 0.5, "instructions": ["go"]}
    (tmp_path / "R2R").mkdir(exist_ok=True)
    (tmp_path / "R2R" / "R2R_val_unseen.json").write_text(json.dumps([good] if entries is None else entries))
    if bboxes is not None or reverie is not None:
        (tmp_path / "REVERIE").mkdir(exist_ok=True)
        if bboxes is not None:
            (tmp_path / "REVERIE" / "BBoxes.json").write_text(json.dumps(bboxes))
        if reverie is not None:
            (tmp_path / "REVERIE" / "REVERIE_val_unseen.json").write_text(json.dumps(reverie))
    return good


def test_connectivity_pose_not_numeric(tmp_path):
    pose = [1, 0, 0, "x", 0, 1, 0, 0, 0, 0, 1, 1, 0, 0, 0, 1]
    _data(tmp_path, records=[{"image_id": "a", "pose": pose, "included": True, "unobstructed": [False]}])
    with pytest.raises(DataError, match=r"tiny_connectivity.json: record 0 is malformed .*not numeric"):
        load_episodes(DataDir(tmp_path), "r2r", "val_unseen")


@pytest.mark.parametrize("heading", [None, "0.5", [1], float("nan")])
def test_r2r_heading_must_be_a_number(tmp_path, heading):
    good = _data(tmp_path)
    (tmp_path / "R2R" / "R2R_val_unseen.json").write_text(json.dumps([{**good, "heading": heading}]))
    with pytest.raises(DataError, match=r"entry 0 \(path_id 7\): 'heading' must be a number"):
        load_episodes(DataDir(tmp_path), "r2r", "val_unseen")


def test_instructions_must_be_strings(tmp_path):
    good = _data(tmp_path)
    (tmp_path / "R2R" / "R2R_val_unseen.json").write_text(json.dumps([{**good, "instructions": [3]}]))
    with pytest.raises(DataError, match="'instructions' must be a list of strings"):
        load_episodes(DataDir(tmp_path), "r2r", "val_unseen")


def test_reverie_bboxes_entries_are_checked_and_their_absence_named(tmp_path):
    entry = {"scan": "tiny", "path_id": 1, "path": ["a", "b"], "heading": 0.0, "instructions": ["find it"], "objId": 5}
    _data(tmp_path, reverie=[entry])
    with pytest.raises(DataError, match=r"REVERIE needs .*BBoxes.json .*which does not exist"):
        load_episodes(DataDir(tmp_path), "reverie", "val_unseen")
    _data(tmp_path, bboxes={"tiny_b": {"5": "a lamp"}}, reverie=[entry])
    with pytest.raises(DataError, match=r"BBoxes.json: entry 'tiny_b', object '5' is not an object"):
        load_episodes(DataDir(tmp_path), "reverie", "val_unseen")
    _data(tmp_path, bboxes={"tiny_b": ["lamp"]}, reverie=[entry])
    with pytest.raises(DataError, match=r"entry 'tiny_b' is not an object of objects"):
        load_episodes(DataDir(tmp_path), "reverie", "val_unseen")


def test_an_empty_split_file_is_named(tmp_path, capsys):
    _data(tmp_path, entries=[])
    assert run_cli("run", "--dataset", "r2r", "--data-dir", tmp_path, "--agent", "oracle",
                   "--output", tmp_path / "run", "--quiet") == 2
    one_line_error(capsys, "R2R_val_unseen.json", "holds no paths")


def test_an_unreachable_goal_is_refused_not_written_as_infinity(tmp_path, capsys):
    good = _data(tmp_path)
    (tmp_path / "R2R" / "R2R_val_unseen.json").write_text(json.dumps([{**good, "path": ["a", "c"]}]))
    # c is in the graph but no edge leads there
    assert run_cli("run", "--dataset", "r2r", "--data-dir", tmp_path, "--agent", "random",
                   "--output", tmp_path / "run", "--quiet") == 2
    one_line_error(capsys, "unreachable", "7_0")
    submission = tmp_path / "s.json"
    submission.write_text(json.dumps([{"instr_id": "7_0", "trajectory": [["a", 0, 0]]}]))
    assert run_cli("score", "--dataset", "r2r", "--data-dir", tmp_path, submission) == 2
    one_line_error(capsys, "unreachable")


def test_metrics_json_is_strict_json():
    from mapgpt_local.rundir import dump_json

    assert json.loads(dump_json({"ne": float("inf"), "x": [float("nan"), 1.0]})) == {"ne": None, "x": [None, 1.0]}


def test_a_preds_row_without_instr_id(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "oracle", "--limit", "2", "--output", out, "--quiet") == 0
    (out / PREDS).write_text((out / PREDS).read_text() + '{"scan": "x"}\n')
    assert run_cli("run", "--agent", "oracle", "--limit", "2", "--output", out, "--quiet") == 2
    one_line_error(capsys, "preds.jsonl: line 3 has no 'instr_id'")


def test_a_corrupt_config_json_on_resume(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "oracle", "--limit", "1", "--output", out, "--quiet") == 0
    (out / "config.json").write_text("{not json")
    assert run_cli("run", "--agent", "oracle", "--limit", "1", "--output", out, "--quiet") == 2
    one_line_error(capsys, "config.json is unreadable")


def test_finished_episodes_without_config_json_are_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "oracle", "--limit", "2", "--output", out, "--quiet") == 0
    (out / "config.json").unlink()
    capsys.readouterr()
    assert run_cli("run", "--agent", "random", "--limit", "2", "--output", out, "--quiet") == 2
    one_line_error(capsys, "holds finished episodes", "no config.json")
    assert not (out / "config.json").exists()  # the oracle's rows are not adopted under the random agent's settings


def test_an_empty_submission_is_an_error(tmp_path, capsys):
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    assert run_cli("score", empty) == 2
    one_line_error(capsys, "empty.json", "the submission is empty")


def test_a_corrupt_episode_log_on_replay(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--backend", "rule", "--limit", "1", "--output", out, "--quiet") == 0
    log = next((out / "episodes").glob("*.json"))
    log.write_text('{"instr_id": "1_0", "steps": [{"step": 0}]}')
    capsys.readouterr()
    assert run_cli("replay", out) == 2
    one_line_error(capsys, log.name, "not a readable episode log")
    assert run_cli("replay", tmp_path / "nowhere") == 2
    one_line_error(capsys, "not a run directory")


def test_output_that_is_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("")
    assert run_cli("run", "--agent", "oracle", "--output", tmp_path / "f", "--quiet") == 2
    one_line_error(capsys, "is a file, not a run directory")


def test_scripted_answers_must_be_strings(tmp_path, capsys):
    script = tmp_path / "s.json"
    script.write_text(json.dumps({"1_0": ["Action: A", 3]}))
    assert run_cli("run", "--backend", "scripted", "--script", script, "--output", tmp_path / "run", "--quiet") == 2
    one_line_error(capsys, "s.json: episode '1_0': answer 1 is int")


def test_score_rejects_duplicates_and_non_viewpoints(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("run", "--agent", "oracle", "--output", out, "--quiet") == 0
    submission = json.loads((out / "submission.json").read_text())
    dup = tmp_path / "dup.json"
    dup.write_text(json.dumps(submission + submission[:1]))
    assert run_cli("score", dup) == 2
    one_line_error(capsys, "entry 21 repeats instr_id '1_0'")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"instr_id": "1_0", "trajectory": [[3.5, 0, 0]]}]))
    assert run_cli("score", bad) == 2
    one_line_error(capsys, "trajectory element 0 is [3.5, 0, 0]")


def test_a_captions_file_that_does_not_exist(tmp_path, capsys):
    assert run_cli("run", "--backend", "rule", "--captions", tmp_path / "nope.json", "--output", tmp_path / "r",
                   "--quiet") == 2
    one_line_error(capsys, "captions file", "nope.json does not exist")


def test_a_folder_given_as_a_gguf_model(tmp_path, capsys):
    require("llama_cpp", extra="llama")
    assert run_cli("run", "--model", tmp_path, "--output", tmp_path / "r", "--quiet") == 2
    one_line_error(capsys, "is a folder", "--backend transformers")


# -- one episode's failure is recorded, the run goes on -----------------------

def test_a_prompt_too_long_fails_its_episode_and_the_run_goes_on(tmp_path, capsys):
    from mapgpt_local.llm.simple import RuleBackend
    from mapgpt_local.runner import run
    from tests.helpers import demo_agent

    class Small(RuleBackend):
        def count_tokens(self, text):
            return len(text.split())

    data = DataDir(demo_data_dir())
    episodes = load_episodes(data, "demo", "demo")[:3]
    agent = demo_agent(data, [])
    # about 400 system words + 1736 answer reserve: steps of the first episode fit, a long one does not
    agent.backend = Small(context_size=2300)
    out = tmp_path / "run"
    metrics = run(data, episodes, agent, out, config={"test": 1}, progress=False)
    failures = [json.loads(l) for l in (out / FAILURES).read_text().splitlines()]
    assert failures and metrics["failed"] == len(failures) and metrics["n"] == 3 - len(failures)
    assert all(f["reason"].startswith(f"episode {f['instr_id']}: the step-") and "--n-ctx" in f["reason"]
               for f in failures)
    assert "recorded in failures.jsonl" in capsys.readouterr().err
    with pytest.raises(MapGPTError, match="the step-"):
        run(data, episodes, agent, tmp_path / "strict", config={"test": 1}, progress=False, fail_fast=True)


def test_a_model_error_in_one_episode_is_recorded(tmp_path):
    from mapgpt_local.errors import ModelError
    from mapgpt_local.llm.simple import RuleBackend
    from mapgpt_local.runner import run
    from tests.helpers import demo_agent

    class FailsOnce(RuleBackend):
        def complete(self, request):
            if request.step.episode_id == "1_1":
                raise ModelError("llama.cpp could not evaluate an image of the prompt (mtmd: 1)")
            return super().complete(request)

    data = DataDir(demo_data_dir())
    agent = demo_agent(data, [])
    agent.backend = FailsOnce()
    out = tmp_path / "run"
    metrics = run(data, load_episodes(data, "demo", "demo")[:3], agent, out, config={}, progress=False)
    assert metrics["n"] == 2 and metrics["failed"] == 1
    assert [r["instr_id"] for r in rows(out)] == ["1_0", "1_2"]
    [failure] = [json.loads(l) for l in (out / FAILURES).read_text().splitlines()]
    assert failure["instr_id"] == "1_1" and "mtmd: 1" in failure["reason"]
    agent.backend = RuleBackend()  # fixed: the resume runs the failed episode and clears the record
    assert run(data, load_episodes(data, "demo", "demo")[:3], agent, out, config={}, progress=False)["n"] == 3
    assert not (out / FAILURES).exists()


@pytest.mark.parametrize("key, default, flag, legacy", [("weight_layout", "plain", "--weight-layout", "repacked"),
                                                        ("forced_tokens", "one-at-a-time", "--forced-tokens", "batch")])
def test_a_run_made_before_a_setting_resumes_with_the_value_it_ran_with(tmp_path, key, default, flag, legacy):
    from mapgpt_local.cli import main

    out = tmp_path / "run"
    assert main(["run", "--backend", "rule", "--limit", "2", "--output", str(out), "--quiet"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config[key] == default
    del config[key]  # as written before the setting existed
    (out / "config.json").write_text(json.dumps(config))
    assert main(["run", "--backend", "rule", "--limit", "2", "--output", str(out), "--quiet"]) == 2
    assert main(["run", "--backend", "rule", "--limit", "2", flag, legacy, "--output", str(out), "--quiet"]) == 0


def test_a_run_that_slows_down_says_so_once():
    from mapgpt_local.runner import SlowdownWatch

    watch = SlowdownWatch()
    assert watch.observe([2.0, 2.1, 1.9]) is None and watch.observe([2.0, 2.2, 2.0]) is None  # the baseline
    assert watch.observe([2.5, 3.0]) is None  # ordinary noise
    message = watch.observe([20.0, 21.0, 19.0])
    assert message and "20.0 s against 2.0 s" in message and "\n" not in message
    assert watch.observe([25.0]) is None  # once
    quick = SlowdownWatch()
    quick.observe([0.01] * 5)
    assert quick.observe([0.3]) is None  # fast calls: below the floor, not worth a warning


def test_every_run_and_row_records_the_code_that_made_it(tmp_path, capsys):
    from mapgpt_local.provenance import code_version, describe
    from mapgpt_local.report import build_report, render_markdown

    out = tmp_path / "run"
    assert run_cli("run", "--agent", "oracle", "--limit", "3", "--output", out, "--quiet") == 0
    now = code_version()
    config = json.loads((out / "config.json").read_text())
    assert config["code"] == now and all(r["code"] == now for r in rows(out))
    if now["commit"]:  # a source checkout
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
        assert head.startswith(now["commit"])
    # the first rows came from other code: a resume goes on, says so, and each row keeps its own
    old = {"version": "0.1.0", "commit": "000000000000", "dirty": False}
    (out / "config.json").write_text(json.dumps({**config, "code": old}))
    first = rows(out)[:2]  # and the third was not finished
    (out / PREDS).write_text("".join(json.dumps({**r, "code": old}) + "\n" for r in first))
    capsys.readouterr()
    assert run_cli("run", "--agent", "oracle", "--limit", "3", "--output", out, "--quiet") == 0
    assert "was started by code 000000000000" in capsys.readouterr().err
    assert [r["code"] for r in rows(out)] == [old, old, now]
    report = build_report([out])
    assert report.rows[0]["code"] == f"000000000000, {describe(now)}"
    assert f"000000000000, {describe(now)}" in render_markdown(report)
