"""eval/grammar_numerics.py on two scripted runs: what it counts without a model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from mapgpt_local.cli import main
from tests.helpers import answer

REPO = Path(__file__).resolve().parents[1]


def scripted_run(folder: Path, answers: list[str], *flags: str) -> Path:
    script = folder.with_suffix(".json")
    script.write_text(json.dumps(answers))
    assert main(["run", "--backend", "scripted", "--script", str(script), "--limit", "2", "--output", str(folder),
                 "--quiet", *flags]) == 0
    return folder


def test_it_finds_where_the_runs_part_and_what_the_grammar_would_have_refused(tmp_path):
    same = [answer("B")] * 40
    other = list(same)
    other[3] = answer("B").replace("Distance: unknown", "Distance: 2 m")  # the first episode's fourth step
    other[5] = "Thought: " + "x" * 1001 + "\nDistance: unknown\nNew Planning: p\nAction: B"  # past the bound
    with_grammar = scripted_run(tmp_path / "g", same)
    without = scripted_run(tmp_path / "n", other, "--no-grammar")
    # the same model answering differently: make the two scripts one identity
    config, theirs = (json.loads((d / "config.json").read_text()) for d in (with_grammar, without))
    theirs.update(script=config["script"], script_digest=config["script_digest"])
    (without / "config.json").write_text(json.dumps(theirs))
    records = [s for p in sorted((without / "episodes").glob("*.json")) for s in json.loads(p.read_text())["steps"]]
    steps, refused_letters = len(records), sum(s["parse_error"] is not None for s in records)
    assert records[5]["parse_error"] is None  # refused for its length alone

    page = tmp_path / "page.md"
    done = subprocess.run([sys.executable, str(REPO / "eval" / "grammar_numerics.py"), str(with_grammar), str(without),
                           "--steps", "0", "--output", str(page)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    text = page.read_text()
    assert refused_letters > 0  # letters not on offer: no grammar would write them
    assert f"admitted {steps - refused_letters - 1} of the {steps} unconstrained answers" in text
    assert "1 never part; the other 1 part first in the field Distance 1." in text

    (without / "config.json").write_text(json.dumps({**theirs, "max_actions": 3}))
    done = subprocess.run([sys.executable, str(REPO / "eval" / "grammar_numerics.py"), str(with_grammar), str(without),
                           "--steps", "0", "--output", str(page)], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "settings that differ: ['max_actions']" in done.stderr
