"""Whole prompts for fixed demo episodes against expected files in tests/golden/.

After a deliberate prompt change, regenerate with ``python -m tests.test_golden_prompts``
and review the diff.
"""

from pathlib import Path

import pytest

import tempfile

from mapgpt_local.cli import main
from mapgpt_local.data import DataDir, demo_data_dir
from mapgpt_local.observe import Observer
from tests.helpers import answer, fake_navgpt, run_demo

GOLDEN = Path(__file__).parent / "golden"
# episode, scripted letters, one_stage
CASES = {
    "r2r_two_stage": ("1_0", "ABCA", False),
    "r2r_one_stage": ("1_0", "ABCA", True),
    "reverie_two_stage": ("12_136_0", "ABBDA", False),
    "reverie_one_stage": ("12_136_0", "ABBDA", True),
    # observations imported from a NavGPT-shaped release (its captions and object lists)
    "r2r_two_stage_imported": ("1_0", "ABCA", False),
}


def imported_observer(data) -> Observer:
    with tempfile.TemporaryDirectory() as tmp:
        release = fake_navgpt(Path(tmp) / "navgpt", data, "demohouse01")
        captions = Path(tmp) / "captions.json"
        assert main(["import-observations", "--navgpt", str(release), "--data-dir", str(data.root),
                     "--output", str(captions), "--quiet"]) == 0
        return Observer.from_data(data, captions=captions)


def render_case(data, name: str) -> str:
    episode_id, letters, one_stage = CASES[name]
    observer = imported_observer(data) if name.endswith("_imported") else None
    _, record = run_demo(data, episode_id, [answer(l) for l in letters], one_stage=one_stage, observer=observer)
    parts = ["### system", record["system"]]
    for step in record["steps"]:
        parts += [f"### step {step['step']} user", step["prompt"]]
        if step["images"]:
            parts += [f"### step {step['step']} images", "\n".join("/".join(Path(p).parts[-2:]) for p in step["images"])]
    return "\n".join(parts) + "\n"


@pytest.mark.parametrize("name", sorted(CASES))
def test_prompt_matches_golden(demo, name):
    expected = (GOLDEN / f"{name}.txt").read_text()
    assert render_case(demo, name) == expected


if __name__ == "__main__":
    data = DataDir(demo_data_dir())
    GOLDEN.mkdir(exist_ok=True)
    for case in CASES:
        (GOLDEN / f"{case}.txt").write_text(render_case(data, case))
        print("wrote", GOLDEN / f"{case}.txt")
