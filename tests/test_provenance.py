"""What records which code made a result: a training on a changed checkout keeps
the patch that makes its commit into the code that ran."""

import subprocess

import pytest

from mapgpt_local import provenance


def git(root, *args):
    subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True)


@pytest.fixture
def checkout(tmp_path):
    root = tmp_path / "repo"
    (root / "mapgpt_local").mkdir(parents=True)
    (root / "mapgpt_local" / "a.py").write_text("x = 1\n")
    (root / "notes.txt").write_text("not code\n")
    (root / "eval" / "results" / "run").mkdir(parents=True)
    (root / "eval" / "results" / "run" / "preds.jsonl").write_text("{}\n")
    git(root, "init", "-q")
    git(root, "-c", "user.name=t", "-c", "user.email=t@t", "add", ".")
    git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    return root


def test_a_clean_checkout_has_no_changes(checkout):
    assert provenance.code_changes(checkout) == ""


def test_changes_hold_edited_tracked_files_and_new_package_files(checkout):
    (checkout / "mapgpt_local" / "a.py").write_text("x = 2\n")
    (checkout / "mapgpt_local" / "new.py").write_text("y = 3\n")
    (checkout / "scratch.py").write_text("outside the code folders\n")
    patch = provenance.code_changes(checkout)
    assert "-x = 1" in patch and "+x = 2" in patch
    assert "mapgpt_local/new.py" in patch and "+y = 3" in patch
    assert "scratch.py" not in patch
    # the patch is what `git apply` takes to turn the commit into the code that ran
    git(checkout, "stash", "-u", "-q")
    (checkout / "p.diff").write_text(patch)
    git(checkout, "apply", "p.diff")
    assert (checkout / "mapgpt_local" / "a.py").read_text() == "x = 2\n"
    assert (checkout / "mapgpt_local" / "new.py").read_text() == "y = 3\n"


def test_record_code_writes_the_patch_beside_the_record(tmp_path, monkeypatch):
    monkeypatch.setattr(provenance, "code_changes", lambda root=None: "diff --git a/x b/x\n")
    code = provenance.record_code(tmp_path / "run")
    assert code["dirty"] is True and code["diff"].startswith("code-") and code["diff"].endswith(".diff")
    assert (tmp_path / "run" / code["diff"]).read_text() == "diff --git a/x b/x\n"
    monkeypatch.setattr(provenance, "code_changes", lambda root=None: "")
    clean = provenance.record_code(tmp_path / "clean")
    assert clean["dirty"] is False and "diff" not in clean and not (tmp_path / "clean").exists()


def test_what_runs_write_into_the_results_folder_is_not_a_code_change(checkout):
    # a kept run's episodes or a training's checkpoint change while it runs: a
    # piece resumed beside them runs the committed code, and its patch stays small
    (checkout / "eval" / "results" / "run" / "preds.jsonl").write_text('{"episode": 2}\n')
    assert provenance.code_changes(checkout) == ""
    (checkout / "notes.txt").write_text("edited\n")
    patch = provenance.code_changes(checkout)
    assert "notes.txt" in patch and "preds.jsonl" not in patch
