"""The evaluation runs kept in the repository (``eval/results/val_unseen``, with
imported observations ``eval/results/val_unseen_captions*``, and the held-out train
episodes ``eval/results/heldout_episodes_captions``) are what their tables say: every
finished episode is one of the run's seeded selection, its scores are the official
scorer's for its own trajectory, and a held-out run's scans are ones its adapter
never trained on."""

import json
from pathlib import Path

import pytest

from mapgpt_local.data.sampling import select_episodes
from mapgpt_local.identity import file_digest
from mapgpt_local.rundir import CONFIG, PREDS, has_episodes, read_config, read_jsonl_rows
from mapgpt_local.runner import score_submission

REPO = Path(__file__).resolve().parents[1]
KEPT = REPO / "eval" / "results" / "val_unseen"
CAPTIONS_FOLDERS = sorted(d for d in (REPO / "eval" / "results").glob("val_unseen_captions*") if d.is_dir())
HELDOUT = REPO / "eval" / "results" / "heldout_episodes_captions"
KEPT_FOLDERS = [KEPT, *CAPTIONS_FOLDERS, HELDOUT]
RUNS = sorted(d for folder in KEPT_FOLDERS if folder.is_dir() for d in folder.glob("*/*") if has_episodes(d))
WITH_CAPTIONS = [d for d in RUNS if d.parents[1] in (*CAPTIONS_FOLDERS, HELDOUT)]
HELDOUT_RUNS = [d for d in RUNS if d.parents[1] == HELDOUT]
# the held-out rows pair with each other, so they share one selection: the scans the
# shipped captions navigator held out of its training
CAPTIONS_NAVIGATOR = REPO / "models" / "gemma3-270m-nav-captions-short" / "training.json"
HELDOUT_SCANS = {s for d in json.loads(CAPTIONS_NAVIGATOR.read_text())["data"] for s in d["holdout_scans"]}
SHIPPED_ADAPTERS = {file_digest(p): p for p in sorted((REPO / "models").glob("*/adapter.gguf"))}


def run_id(run_dir: Path) -> str:
    return f"{run_dir.parents[1].name}/{run_dir.parent.name}/{run_dir.name}"


def shipped_adapter(digest: str) -> Path | None:
    """The adapter under models/ with this sha256, if the repository ships it."""
    return SHIPPED_ADAPTERS.get(digest)


def test_there_are_kept_runs():
    assert RUNS, f"no finished runs under {KEPT}"
    assert all((d / CONFIG).is_file() for d in RUNS)


@pytest.mark.parametrize("run_dir", RUNS, ids=run_id)
def test_a_kept_run_rescores_from_its_trajectories(run_dir, real_data, tmp_path):
    config = read_config(run_dir)
    assert config["split"] == ("train" if run_dir in HELDOUT_RUNS else "val_unseen") and config["seed"] == 0
    chosen = select_episodes(real_data, config["dataset"], config["split"], sample=config["sample"],
                             seed=config["seed"], scans=config.get("scans"))
    rows = list(read_jsonl_rows(run_dir / PREDS)[0].values())
    assert {r["instr_id"] for r in rows} <= {ep.id for ep in chosen}
    submission = tmp_path / "submission.json"
    submission.write_text(json.dumps([{"instr_id": r["instr_id"], "trajectory": r["trajectory"]} for r in rows]))
    _, scores = score_submission(real_data, chosen, submission)
    mine = {s["instr_id"]: s for s in scores}
    for row in rows:
        for key in ("sr", "osr", "spl", "ne", "ndtw"):
            assert row["scores"][key] == pytest.approx(mine[row["instr_id"]][key], abs=1e-9), (row["instr_id"], key)
    if config.get("lora_digest") and run_dir not in HELDOUT_RUNS:
        # a val-unseen row's adapter is one the repository ships (a held-out row may try one it does not)
        assert shipped_adapter(config["lora_digest"]), f"the adapter the run loaded ({config['lora_path']}) is not in models/"


@pytest.mark.parametrize("run_dir", HELDOUT_RUNS, ids=run_id)
def test_a_kept_heldout_run_ran_on_scans_its_adapter_never_trained_on(run_dir):
    config = read_config(run_dir)
    scans = set(config["scans"].split(","))
    assert scans == HELDOUT_SCANS, sorted(scans ^ HELDOUT_SCANS)
    adapter = shipped_adapter(config["lora_digest"]) if config.get("lora_digest") else None
    while adapter:  # the adapter, then the one its training started from, and so on
        record = json.loads((adapter.parent / "training.json").read_text())
        for data in record["data"]:
            assert scans <= set(data["holdout_scans"]), (data["folder"], sorted(scans - set(data["holdout_scans"])))
        start = record.get("init_adapter_sha256")
        adapter = shipped_adapter(start) if start else None


@pytest.mark.parametrize("run_dir", WITH_CAPTIONS, ids=run_id)
def test_a_kept_captions_run_read_imported_observations(run_dir):
    config = read_config(run_dir)
    assert config["captions"] and config["captions_file"], "a captions row names its captions file and digest"
    moves = [o["text"] for f in sorted((run_dir / "episodes").glob("*.json"))[:20]
             for step in json.loads(f.read_text())["steps"] for o in step["options"] if o["kind"] == "move"]
    blind = sum("<nothing recognisable>" in t for t in moves)
    assert moves and blind < 0.05 * len(moves), f"{blind} of {len(moves)} move options read <nothing recognisable>"
