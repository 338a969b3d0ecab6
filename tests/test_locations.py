"""Records that read the same on every machine: a run's identity names files by
paths relative to the repository (or as outside it) and by their digests, and the
commands that read a run back find its data by those digests."""

import json
import shutil

import pytest

from mapgpt_local.cli import main
from mapgpt_local.locations import OUTSIDE, local_path, portable_path, repository_root
from mapgpt_local.rundir import LOCAL, read_config

REPO = repository_root()


def run_cli(*args):
    return main([*map(str, args)])


def absolute_paths(value, found):
    if isinstance(value, dict):
        for v in value.values():
            absolute_paths(v, found)
    elif isinstance(value, list):
        for v in value:
            absolute_paths(v, found)
    elif isinstance(value, str) and value.startswith("/"):
        found.append(value)
    return found


def test_portable_paths(tmp_path):
    assert REPO is not None  # the tests run from the source checkout
    assert portable_path(REPO / "models" / "registry.json") == "models/registry.json"
    assert portable_path(tmp_path / "vln-data") == f"{OUTSIDE}/vln-data"
    assert portable_path("models/registry.json") == "models/registry.json"
    assert portable_path(f"{OUTSIDE}/x") == f"{OUTSIDE}/x"
    assert local_path("models/registry.json") == REPO / "models" / "registry.json"
    assert local_path(f"{OUTSIDE}/x") is None


def test_a_runs_identity_holds_no_absolute_path_and_its_data_is_found_again(tmp_path, monkeypatch):
    data = tmp_path / "my-data"
    shutil.copytree(REPO / "mapgpt_local" / "data" / "demo", data)
    adapter_free = ["--backend", "rule", "--data-dir", data, "--limit", "2", "--quiet"]
    out = tmp_path / "run"
    assert run_cli("run", *adapter_free, "--output", out) == 0
    config = read_config(out)
    assert absolute_paths(config, []) == []
    assert config["data_dir"] == f"{OUTSIDE}/my-data"
    # this machine's own hint, outside the identity
    assert json.loads((out / LOCAL).read_text())["data_dir"] == str(data.resolve())
    assert run_cli("run", *adapter_free, "--output", out) == 0  # resumes: same identity
    assert run_cli("view", out, "--output", tmp_path / "a.html") == 0
    # without the hint, $MAPGPT_DATA is tried, and taken only if it holds the run's data
    (out / LOCAL).unlink()
    monkeypatch.setenv("MAPGPT_DATA", str(data))
    assert run_cli("view", out, "--output", tmp_path / "b.html") == 0
    other = tmp_path / "other-data"
    shutil.copytree(data, other)
    demo = other / "R2R" / "R2R_demo.json"
    demo.write_text(demo.read_text().replace("Walk", "Run", 1))
    monkeypatch.setenv("MAPGPT_DATA", str(other))
    assert run_cli("view", out, "--output", tmp_path / "c.html") == 2
    assert run_cli("view", out, "--data-dir", other, "--output", tmp_path / "c.html") == 2
    assert run_cli("view", out, "--data-dir", data, "--output", tmp_path / "c.html") == 0


def test_an_older_identity_with_absolute_paths_resumes(tmp_path):
    out = tmp_path / "run"
    args = ["run", "--backend", "rule", "--limit", "2", "--quiet", "--output", out]
    assert run_cli(*args) == 0
    config = json.loads((out / "config.json").read_text())
    config["data_dir"] = str(REPO / "mapgpt_local" / "data" / "demo")  # as identities were written before
    config.pop("model_name", None)
    (out / "config.json").write_text(json.dumps(config))
    assert run_cli(*args) == 0


@pytest.mark.parametrize("folder", ["eval/results", "models"])
def test_committed_results_and_records_name_no_machine_path(folder):
    """Result tables, kept run identities and model records read the same anywhere."""
    found = []
    for path in sorted((REPO / folder).rglob("*")):
        if path.suffix == ".md":
            text = path.read_text()
            found += [f"{path.relative_to(REPO)}: {w}" for w in ("/work/", "/root/", "/home/", "/tmp/") if w in text]
        elif path.name in ("config.json", "training.json", "registry.json"):
            found += [f"{path.relative_to(REPO)}: {p}" for p in absolute_paths(json.loads(path.read_text()), [])]
    assert found == []
