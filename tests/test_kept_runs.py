"""The evaluation runs kept in the repository (``eval/results/val_unseen``, and with
imported observations ``eval/results/val_unseen_captions*``) are what
their tables say: every finished episode is one of the run's seeded selection, and
its scores are the official scorer's for its own trajectory."""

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
KEPT_FOLDERS = [KEPT, *CAPTIONS_FOLDERS]
RUNS = sorted(d for folder in KEPT_FOLDERS if folder.is_dir() for d in folder.glob("*/*") if has_episodes(d))


def test_there_are_kept_runs():
    assert RUNS, f"no finished runs under {KEPT}"
    assert all((d / CONFIG).is_file() for d in RUNS)


@pytest.mark.parametrize("run_dir", RUNS, ids=[f"{d.parents[1].name}/{d.parent.name}/{d.name}" for d in RUNS])
def test_a_kept_run_rescores_from_its_trajectories(run_dir, real_data, tmp_path):
    config = read_config(run_dir)
    assert config["split"] == "val_unseen" and config["seed"] == 0
    chosen = select_episodes(real_data, config["dataset"], config["split"], sample=config["sample"],
                             seed=config["seed"])
    rows = list(read_jsonl_rows(run_dir / PREDS)[0].values())
    assert {r["instr_id"] for r in rows} <= {ep.id for ep in chosen}
    submission = tmp_path / "submission.json"
    submission.write_text(json.dumps([{"instr_id": r["instr_id"], "trajectory": r["trajectory"]} for r in rows]))
    _, scores = score_submission(real_data, chosen, submission)
    mine = {s["instr_id"]: s for s in scores}
    for row in rows:
        for key in ("sr", "osr", "spl", "ne", "ndtw"):
            assert row["scores"][key] == pytest.approx(mine[row["instr_id"]][key], abs=1e-9), (row["instr_id"], key)
    if config.get("lora_digest"):
        # an adapter the repository ships is the one the run loaded
        shipped = REPO / "models" / Path(config["lora_path"]).parent.name / Path(config["lora_path"]).name
        assert shipped.is_file() and file_digest(shipped) == config["lora_digest"]


@pytest.mark.parametrize("run_dir", [d for d in RUNS if d.parents[1] in CAPTIONS_FOLDERS],
                         ids=lambda d: f"{d.parents[1].name}/{d.parent.name}/{d.name}")
def test_a_kept_captions_run_read_imported_observations(run_dir):
    config = read_config(run_dir)
    assert config["captions"] and config["captions_file"], "a captions row names its captions file and digest"
    moves = [o["text"] for f in sorted((run_dir / "episodes").glob("*.json"))[:20]
             for step in json.loads(f.read_text())["steps"] for o in step["options"] if o["kind"] == "move"]
    blind = sum("<nothing recognisable>" in t for t in moves)
    assert moves and blind < 0.05 * len(moves), f"{blind} of {len(moves)} move options read <nothing recognisable>"
