"""The navigator pipeline: expert labels, training data, LoRA training and export."""

import argparse
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mapgpt_local.cli import main
from mapgpt_local.errors import MapGPTError
from mapgpt_local.decoding.constraint import AnswerConstraint, render_regex
from mapgpt_local.mapgpt.parse import parse_answer
from mapgpt_local.navigator.expert import clauses_done, instruction_clauses, plain_text
from mapgpt_local.navigator.make_data import read_rows
from mapgpt_local.navigator.samples import batch_rows, Sample, shared_prefix

from conftest import require

REPO = Path(__file__).resolve().parents[1]


def cli(*args):
    return main([*map(str, args)])


def make_demo_data(folder: Path, *extra) -> list[dict]:
    assert cli("make-data", "--backend", "rule", "--output", folder, "--quiet", *extra) == 0
    return read_rows(folder / "train.jsonl")


# --- expert ------------------------------------------------------------------

def test_instruction_clauses_and_progress():
    clauses = instruction_clauses("Walk past the sofa, then turn left. Go up the stairs and then stop; wait at the top!")
    assert clauses == ["Walk past the sofa", "turn left", "Go up the stairs", "stop", "wait at the top"]
    assert [clauses_done(5, f) for f in (0.0, 0.19, 0.2, 0.99, 1.0)] == [0, 0, 1, 4, 5]
    assert plain_text('caf\u00e9 "quoted"\\ \n line') == "cafe 'quoted'/ line"


def test_expert_labels_reproduce_the_shortest_path(tmp_path):
    """Replaying the expert's answers through run: every demo episode succeeds, and
    with stop allowed from the start the walk is the shortest path (SPL 100)."""
    for stop_after, want_spl in (("0", 100.0), ("3", None)):
        data = tmp_path / f"data{stop_after}"
        rows = make_demo_data(data, "--detour", "0", "--variants", "map", "--stop-after", stop_after)
        script = {}
        for row in rows:
            script.setdefault(row["episode"], []).append(row["target"])
        (tmp_path / "script.json").write_text(json.dumps(script))
        out = tmp_path / f"run{stop_after}"
        assert cli("run", "--backend", "scripted", "--script", tmp_path / "script.json", "--output", out,
                   "--stop-after", stop_after, "--quiet") == 0
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["n"] == 21 and metrics["sr"] == 100.0
        if want_spl is not None:
            assert metrics["spl"] == pytest.approx(want_spl)


def rows_of_two_thought_styles(tmp_path, first: str, second: str):
    """The demo's make-data rows with two --expert-thought styles, checked to hold the same
    states, actions, distances and plans: (row, row, parsed answer, parsed answer) pairs."""
    a = make_demo_data(tmp_path / first, "--variants", "map", "--expert-thought", first)
    b = make_demo_data(tmp_path / second, "--variants", "map", "--expert-thought", second)
    assert len(a) == len(b) > 21
    pairs = []
    for x, y in zip(a, b):
        assert (x["id"], x["messages"], x["executed"]) == (y["id"], y["messages"], y["executed"])
        px, py = parse_answer(x["target"], list(x["labels"])), parse_answer(y["target"], list(y["labels"]))
        assert (px.action, px.distance, px.planning) == (py.action, py.distance, py.planning)
        pairs.append((x, y, px, py))
    return pairs


def test_a_short_expert_thought_keeps_the_states_and_the_choice(tmp_path):
    """--expert-thought short: the same states, actions, distances and plans, a Thought
    without the account of what is done that still names the move, and summary.json
    records the style."""
    from mapgpt_local.cli import build_parser
    from mapgpt_local.navigator.agreement import thought_move
    from mapgpt_local.navigator.expert import THOUGHT_STYLES, expert_answer

    n_moves = 0
    for f, s, fa, sa in rows_of_two_thought_styles(tmp_path, "full", "short"):
        assert len(sa.thought) < len(fa.thought) and fa.thought.endswith(sa.thought)
        assert "Done so far" not in sa.thought and "just started" not in sa.thought
        if thought_move(f["target"]) is not None:
            n_moves += 1
            assert thought_move(s["target"]) == thought_move(f["target"])
    assert n_moves > 21
    summary = json.loads((tmp_path / "short" / "summary.json").read_text())
    assert summary["settings"]["expert_thought"] == "short"
    choices = next(a.choices for a in _subparser(build_parser(), "make-data")._actions
                   if a.dest == "expert_thought")
    assert tuple(choices) == THOUGHT_STYLES
    with pytest.raises(ValueError, match="thought_style"):
        expert_answer(None, None, "", [], thought_style="long")


def test_the_next_clause_is_read_from_short_and_seen_first_thoughts():
    from mapgpt_local.navigator.expert import next_clause

    assert next_clause("Thought: Next: 'go up the stairs'. So I go up to Place 3: <stairs>.") == "go up the stairs"
    assert next_clause("Thought: Next: 'it's the hall'. I see <a hall>. So I go forward to Place 2.") == "it's the hall"
    assert next_clause("Thought: I have followed the whole instruction and reached the destination") is None


def test_a_seen_first_thought_writes_the_observation_before_the_move(tmp_path):
    """--expert-thought seen-first: the short Thought's rows with the chosen option's
    observation moved before its direction and place; the Thought still names the same
    move, and the clause, distance, plan and action are the short Thought's."""
    from mapgpt_local.navigator.agreement import thought_move
    from mapgpt_local.navigator.expert import split_observation

    assert split_observation("go forward to Place 4: <a hall>, which also includes <a lamp>") == (
        "go forward to Place 4", "<a hall>, which also includes <a lamp>")
    assert split_observation("stop") == ("stop", "")
    n_moved = 0
    for a, b, sa, sb in rows_of_two_thought_styles(tmp_path, "short", "seen-first"):
        assert thought_move(a["target"]) == thought_move(b["target"])
        found = re.fullmatch(r"(Next: '.*'\.) So I (.*?): (<.*>)\.", sa.thought)
        if found:
            n_moved += 1
            assert sb.thought == f"{found.group(1)} I see {found.group(3)}. So I {found.group(2)}."
        else:
            assert sb.thought == sa.thought
    assert n_moved > 21
    assert json.loads((tmp_path / "seen-first" / "summary.json").read_text())["settings"]["expert_thought"] == "seen-first"


def test_a_current_and_next_plan_names_the_clause_the_move_serves(tmp_path):
    """--expert-plan current-and-next: the same states, Thoughts, actions and distances;
    each move's plan names the clause its Thought says comes next before the clause after
    it, and the next prompt's Previous Planning is that plan."""
    from mapgpt_local.cli import build_parser
    from mapgpt_local.navigator.expert import PLAN_STYLES, expert_answer, next_clause

    a = make_demo_data(tmp_path / "next", "--variants", "map", "--expert-thought", "short")
    b = make_demo_data(tmp_path / "both", "--variants", "map", "--expert-thought", "short",
                       "--expert-plan", "current-and-next")
    assert len(a) == len(b) > 21
    n_named = 0
    for x, y in zip(a, b):
        assert (x["id"], x["executed"], x["labels"]) == (y["id"], y["executed"], y["labels"])
        px, py = parse_answer(x["target"], list(x["labels"])), parse_answer(y["target"], list(y["labels"]))
        assert (px.action, px.distance, px.thought) == (py.action, py.distance, py.thought)
        clause = next_clause(x["target"])
        if clause is not None and ", then '" in px.planning:
            n_named += 1
            move, _, later = px.planning.partition(", then '")
            assert py.planning == f"{move} for '{clause}', then '{later}"
        else:
            assert py.planning == px.planning
    assert n_named > 21
    by_id = {r["id"]: r for r in b}
    n_carried = 0
    for r in b:
        episode, variant, step = r["id"].rsplit(":", 2)
        before = by_id.get(f"{episode}:{variant}:{int(step) - 1}")
        if before is not None and before["executed"] == "expert":
            plan = parse_answer(before["target"], list(before["labels"])).planning
            assert f"Previous Planning:\n{plan}\n" in r["messages"][-1]["content"]
            n_carried += 1
    assert n_carried > 10
    assert json.loads((tmp_path / "both" / "summary.json").read_text())["settings"]["expert_plan"] == "current-and-next"
    choices = next(a.choices for a in _subparser(build_parser(), "make-data")._actions if a.dest == "expert_plan")
    assert tuple(choices) == PLAN_STYLES
    with pytest.raises(ValueError, match="plan_style"):
        expert_answer(None, None, "", [], plan_style="later")


def _subparser(parser, name):
    import argparse

    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices[name]


def test_shortest_options_tie_equal_routes_and_prefer_moves():
    """A diamond: from h, a and b both lead to the goal g in 2 m (b's route off by float
    noise), c is longer. Both ties are the expert's; the pick is the move before the
    global move, then option order; at the goal only stop is."""
    import networkx as nx
    from mapgpt_local.llm.base import OfferedOption
    from mapgpt_local.navigator.agreement import expert_labels
    from mapgpt_local.navigator.expert import expert_option, shortest_options
    from mapgpt_local.data.episodes import Episode
    from mapgpt_local.sim.graph import NavGraph

    g = nx.Graph()
    g.add_weighted_edges_from([("h", "a", 1.0), ("a", "g", 1.0), ("h", "b", 1.0 + 1e-9), ("b", "g", 1.0),
                               ("h", "c", 1.5), ("c", "g", 1.5)])
    graph = NavGraph("diamond", g, {v: (0.0, 0.0, 0.0) for v in g})
    options = [OfferedOption("A", "stop", "stop"), OfferedOption("B", "global", "go to b", 2, "b"),
               OfferedOption("C", "move", "go to c", 3, "c"), OfferedOption("D", "move", "go to a", 1, "a")]
    assert [o.label for o in shortest_options(graph, "h", "g", options)] == ["B", "D"]
    assert expert_labels(graph, "g", "h", options) == {"B", "D"}
    episode = Episode(id="e", task="r2r", scan="diamond", path_id=0, instruction="go", path=("h", "a", "g"), heading=0.0)
    assert expert_option(graph, episode, "h", options).label == "D"
    assert expert_option(graph, episode, "h", options[:3]).label == "B"  # no move ties: the global move
    assert expert_labels(graph, "g", "g", options) == {"A"}
    assert expert_labels(graph, "g", "g", options[1:]) == {"B", "D"}  # stop not offered: out and back
    assert shortest_options(graph, "h", "g", options[:1]) == []


def test_expert_agreement_reads_a_runs_own_decisions(tmp_path):
    """The expert's replayed answers are the expert's choice at every decision; the
    rule's are not always, and chance lies strictly between."""
    from mapgpt_local.navigator.agreement import run_choices, thought_move

    rows = make_demo_data(tmp_path / "data", "--detour", "0", "--variants", "map", "--stop-after", "0")
    script = {}
    for row in rows:
        script.setdefault(row["episode"], []).append(row["target"])
    (tmp_path / "script.json").write_text(json.dumps(script))
    expert, rule = tmp_path / "expert", tmp_path / "rule"
    assert cli("run", "--backend", "scripted", "--script", tmp_path / "script.json", "--output", expert,
               "--stop-after", "0", "--quiet") == 0
    assert cli("run", "--backend", "rule", "--output", rule, "--stop-after", "0", "--quiet") == 0
    scored = run_choices(expert)
    assert len(scored) == 21 and all(c.expert == c.decisions > 0 for c in scored)
    # the expert's Thought names each move it makes, and its action takes it
    assert sum(c.thought_moves for c in scored) > 21 and all(c.acted_on_thought == c.thought_moves for c in scored)
    assert 0 < sum(c.by_chance for c in scored) < sum(c.decisions for c in scored)
    assert all(c.thought_expert == c.thought_moves for c in scored)
    assert all(0 < c.thought_by_chance < c.thought_moves for c in scored if c.thought_moves)
    # the same Thoughts followed by another option's letter: the actions stop being the
    # expert's, and the figure that scores the Thought alone does not move
    swapped = 0
    for log in (expert / "episodes").glob("*.json"):
        record = json.loads(log.read_text())
        for step in record["steps"]:
            others = [o for o in step["options"] if o["label"] != step["action"]["label"] and o["kind"] != "stop"]
            if others and thought_move(step["raw"]) is not None:
                step["action"] = {**step["action"], "label": others[0]["label"], "text": others[0]["text"]}
                swapped += 1
        log.write_text(json.dumps(record))
    rescored = run_choices(expert)
    assert swapped > 21 and sum(c.expert for c in rescored) < sum(c.expert for c in scored)
    assert sum(c.acted_on_thought for c in rescored) < sum(c.thought_moves for c in rescored)
    assert [c.thought_expert for c in rescored] == [c.thought_expert for c in scored]
    by_rule = run_choices(rule)
    assert len(by_rule) == 21 and sum(c.expert for c in by_rule) < sum(c.decisions for c in by_rule)
    assert run_choices(tmp_path / "nothing-logged") == []
    # a data directory given is the one read, and checked against the run's digests
    from mapgpt_local.data.datasets import default_data_dir
    from mapgpt_local.errors import DataError

    assert run_choices(rule, default_data_dir()) == by_rule
    with pytest.raises(DataError, match="data/connectivity does not exist"):
        run_choices(rule, tmp_path / "data")  # make-data's folder, not a data directory


def test_the_move_a_thought_names_is_read_as_the_expert_writes_it():
    from mapgpt_local.navigator.agreement import option_place, thought_move

    answer = "Thought: Next: 'go up'. So I turn right to Place 14: <stairs>.\nDistance: 3 m\nAction: C"
    assert thought_move(answer) == "14"
    assert thought_move("Thought: I am at the goal. So I stop.\nAction: A") is None
    assert thought_move("Thought: Place 3 looks right.\nAction: B") is None  # no move said
    assert option_place("go forward to Place 7: <a hallway>, which also includes <door>") == "7"
    assert option_place("stop") is None


def test_the_options_a_thought_names_are_read_with_the_map_and_without():
    from mapgpt_local.llm.base import OfferedOption
    from mapgpt_local.navigator.agreement import named_share, thought_labels

    mapped = [OfferedOption("A", "stop", "stop"), OfferedOption("B", "move", "turn left to Place 4: <a hallway>", 4),
              OfferedOption("C", "move", "go forward to Place 7: <stairs>", 7)]
    assert thought_labels("Thought: Next: 'go up'. So I go forward to Place 7.\nAction: B", mapped) == {"C"}
    assert thought_labels("Thought: So I go forward to Place 9.\nAction: B", mapped) == frozenset()  # not offered
    assert thought_labels("Thought: I am at the goal, so I stop here.\nAction: A", mapped) is None
    plain = [OfferedOption("A", "stop", "stop"), OfferedOption("B", "move", "turn left to <a hallway with a door>"),
             OfferedOption("C", "move", "turn right to <a caf\u00e9 with a \"stove\">")]
    assert thought_labels("Thought: Next: 'walk out'. So I turn left to <a hallway with a door>.\nAction: C",
                          plain) == {"B"}
    # the expert writes the option's text in the characters its grammar admits
    assert thought_labels("Thought: So I turn right to <a cafe with a 'stove'>.\nAction: C", plain) == {"C"}
    assert thought_labels("Thought: So I turn left to <a hallway>.\nAction: B", plain) is None  # another text
    # two neighbours in one view read alike: the words name both, and are half right
    assert named_share(frozenset("BC"), frozenset("B")) == 0.5 and named_share(frozenset(), frozenset("B")) == 0


def test_compare_without_running_tabulates_the_rows_as_they_stand(tmp_path):
    """``compare --no-run`` starts nothing: the rows with runs are reported on the
    episodes all of them finished (a row still running shows its count), the rest are
    named as not started."""
    rows = tmp_path / "rows" / "r2r"
    assert cli("run", "--backend", "rule", "--output", rows / "rule", "--quiet") == 0
    assert cli("run", "--agent", "random", "--output", rows / "random", "--limit", "5", "--quiet") == 0
    (rows / "base-model").mkdir()  # a row that made its folder but finished nothing
    out = tmp_path / "table.md"
    done = subprocess.run([sys.executable, str(REPO / "eval" / "navigator.py"), "compare", "--map-adapter", "none.gguf",
                           "--tasks", "r2r", "--runs-dir", str(tmp_path / "rows"), "--no-run", "--output", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    assert "Not started yet" in text and "base model (Gemma 3 270M); trained, map; trained, map, no grammar" in text
    assert "compared on the 5 episodes every run finished (finished: rule 21, random 5)" in text
    table = [line for line in text.splitlines() if line.startswith("| rule |") or line.startswith("| random |")]
    assert len(table) == 4  # rule: metrics and decisions; random: metrics and the paired difference to rule
    assert not list((tmp_path / "rows" / "r2r").glob("trained*"))
    assert "| question |" not in text  # no question has both of its rows


def load_navigator_script():
    """eval/navigator.py as a module (a script, not part of the package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("navigator_script", REPO / "eval" / "navigator.py")
    navigator = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(navigator)
    return navigator


def test_the_base_model_rows_run_the_registry_base_without_an_adapter():
    """The default model carries the navigator's adapter, so a base row that named no
    model would run the navigator: it names the registry's base, or the user's own."""
    from mapgpt_local.cli import build_parser
    from mapgpt_local.llm.registry import ModelRegistry

    navigator = load_navigator_script()
    registry = ModelRegistry.load()

    def adapter(flags):
        return registry.resolve(build_parser().parse_args(["run", *flags]).model, backend="llama-cpp").lora_path()

    base = dict(navigator.compare_grid("r2r", Path("map.gguf"), None, ["--threads", "1"]))["base model (Gemma 3 270M)"]
    assert adapter([]) is not None and adapter(base) is None
    assert navigator.base_model(["--model", "mine.gguf"]) == []


def test_states_gives_each_adapter_the_shared_flags_then_its_own():
    navigator = load_navigator_script()
    own = dict([navigator.named_flags("biased=--stop-bias 0.5 --threads 1")])
    assert own == {"biased": ["--stop-bias", "0.5", "--threads", "1"]}
    shared = ["--captions", "c.json"]
    assert navigator.adapter_run_flags("biased", Path("a.gguf"), shared, own) == [
        "--captions", "c.json", "--stop-bias", "0.5", "--threads", "1", "--lora", "a.gguf"]
    assert navigator.adapter_run_flags("plain", Path("a.gguf"), shared, own) == ["--captions", "c.json", "--lora", "a.gguf"]
    assert navigator.adapter_run_flags("base", None, [], {"base": ["--model", "m.gguf"]}) == ["--model", "m.gguf"]
    for bad in ("biased", "biased=", "=--threads 1"):
        with pytest.raises(argparse.ArgumentTypeError, match="give NAME=FLAGS"):
            navigator.named_flags(bad)


def test_states_split_stops_from_moves():
    """The states table's stop/move split: an answer's stop counts at the expert's
    stop, a stop where the expert moves counts apart, and states without a stop option
    are moves."""
    navigator = load_navigator_script()

    def row(options):
        return {"messages": [{"role": "user", "content": f"Instruction: x\nAction options (step 1): {options!r}"}]}

    with_stop = row(["A. stop", "B. go forward to Place 1: <a hall>", "C. turn left to Place 2: <a door>"])
    no_stop = row(["A. go forward to Place 1: <a hall>", "B. turn left to Place 2: <a door>"])
    rows = [with_stop, with_stop, with_stop, with_stop, no_stop]
    answers = [{"expert": "A", "chosen": "A"},   # stopped at the expert's stop
               {"expert": "A", "chosen": "B"},   # moved on past it
               {"expert": "B", "chosen": "A"},   # stopped where the expert moves
               {"expert": "C", "chosen": "C"},   # the expert's move
               {"expert": "A", "chosen": "A"}]   # A is a move here
    got = navigator.stop_figures(rows, answers)
    assert got == {"expert_stops": 2, "stopped_there": 1, "stopped_early": 1, "on_moves": [0.0, 1.0, 1.0]}


def test_states_thought_columns_count_only_answers_that_name_a_move():
    """The Thought columns: a share among the answers whose Thought names a move, its
    interval over resampled states, and a difference to the first adapter paired by
    state (nothing to compare is an empty cell, not a zero)."""
    import numpy as np

    navigator = load_navigator_script()
    row = {"messages": [{"role": "user", "content": "Instruction: x\nAction options (step 1): "
                         "['A. stop', 'B. go forward to Place 1: <a hall>', 'C. turn left to Place 2: <a door>']"}]}
    answers = [{"expert": "B", "chosen": "B", "text": "Thought: Next: 'x'. So I go forward to Place 1: <a hall>."},
               {"expert": "B", "chosen": "C", "text": "Thought: Next: 'x'. So I go forward to Place 1: <a hall>."},
               {"expert": "C", "chosen": "C", "text": "Thought: Next: 'x'. So I turn left to Place 2: <a door>."},
               {"expert": "A", "chosen": "A", "text": "Thought: I have followed the whole instruction."}]
    got = navigator.thought_figures([row] * 4, answers)
    assert got == {"names": [1.0, 1.0, 1.0, 0.0], "right": [1.0, 1.0, 1.0, 0.0], "agree": [1.0, 0.0, 1.0, 0.0]}
    agree, names = np.array(got["agree"]), np.array(got["names"])
    idx = navigator.resample_indices(4, 500, 0)
    cell, diff = navigator.ratio_cells(agree, names, idx)
    assert cell.startswith("66.7% [") and diff == ""
    low, high = (float(v) for v in cell[cell.index("[") + 1:-1].split(", "))
    assert 0 <= low < 66.7 < high <= 100
    assert navigator.ratio_cells(agree, names, idx, (agree, names))[1] == "+0.0 [+0.0, +0.0]"
    always = np.array([1.0, 1.0, 1.0, 0.0])
    _, better = navigator.ratio_cells(always, names, idx, (agree, names))
    assert better.startswith("+33.3 [+0.0, ")
    assert navigator.ratio_cells(np.zeros(4), np.zeros(4), idx) == ("", "")


def test_states_clause_table_splits_following_the_instruction_from_choosing():
    """The clause figures: only states whose expert label names a next clause count;
    an answer naming the same clause (short or seen-first spelling) counts as following,
    and its choice is scored apart from the answers that name another or none."""
    navigator = load_navigator_script()
    move = {"target": "Thought: Next: 'go up'. So I go up to Place 1: <stairs>.\nAction: B"}
    stop = {"target": "Thought: I have followed the whole instruction and reached the destination.\nAction: A"}
    answers = [{"expert": "B", "chosen": "B", "text": "Thought: Next: 'go up'. I see <stairs>. So I go up to Place 1."},
               {"expert": "B", "chosen": "C", "text": "Thought: Next: 'go up'. So I turn left to Place 2: <a door>."},
               {"expert": "B", "chosen": "B", "text": "Thought: Next: 'enter the hall'. So I go up to Place 1: <x>."},
               {"expert": "B", "chosen": "A", "text": "Thought: I have followed the whole instruction."},
               {"expert": "A", "chosen": "A", "text": "Thought: Next: 'go up'. So I go up to Place 1: <stairs>."}]
    got = navigator.clause_figures([move] * 4 + [stop], answers)
    assert got == {"moves": [1.0, 1.0, 1.0, 1.0, 0.0], "same": [1.0, 1.0, 0.0, 0.0, 0.0],
                   "other": [0.0, 0.0, 1.0, 1.0, 0.0], "same_right": [1.0, 0.0, 0.0, 0.0, 0.0],
                   "other_right": [0.0, 0.0, 1.0, 0.0, 0.0]}


def test_states_answers_another_folders_prompts_of_the_same_states(tmp_path):
    """--adapter-data: an adapter answers another make-data folder's prompts of the same
    states (checked: ids, options, expert's actions), its kept answers name that folder,
    and answers kept for --data's prompts are not taken for them."""
    from mapgpt_local.identity import file_digest

    navigator = load_navigator_script()
    for name, plan in (("next", "next"), ("both", "current-and-next")):
        make_demo_data(tmp_path / name, "--variants", "map", "--expert-thought", "short", "--expert-plan", plan)
        (tmp_path / name / "train.jsonl").rename(tmp_path / name / "heldout.jsonl")
    rows = navigator.heldout_states(tmp_path / "next", "map", None)
    other = navigator.heldout_states(tmp_path / "both", "map", None)
    navigator.same_states(rows, other, tmp_path / "both")
    assert sum(a["messages"] != b["messages"] for a, b in zip(rows, other)) > 10
    lora = tmp_path / "a.gguf"
    lora.write_bytes(b"not read: every answer is kept")
    answers = tmp_path / "runs" / "states"
    answers.mkdir(parents=True)

    expert = {r["id"]: parse_answer(r["target"], list(r["labels"])).action for r in rows}

    def keep(name, header):
        lines = [json.dumps({"run_flags": ["--lora", str(lora)], "lora_sha256": file_digest(lora)} | header)]
        lines += [json.dumps({"id": r["id"], "options": len(r["labels"]), "expert": expert[r["id"]],
                              "chosen": expert[r["id"]], "seconds": 1.0, "text": r["target"]}) for r in rows]
        (answers / f"{name}.jsonl").write_text("\n".join(lines) + "\n")

    keep("plain", {})
    keep("tracked", {"data": str(tmp_path / "both")})
    page = tmp_path / "states.md"
    command = [sys.executable, str(REPO / "eval" / "navigator.py"), "states", "--data", str(tmp_path / "next"),
               "--adapter", f"plain={lora}", f"tracked={lora}", "--adapter-data", f"tracked={tmp_path / 'both'}",
               "--runs-dir", str(tmp_path / "runs"), "--output", str(page)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    row = next(line for line in page.read_text().splitlines() if line.startswith("| tracked ("))
    assert f"the prompts of `{tmp_path / 'both'}`" in row and "| 100.0 [" in row
    keep("tracked", {})  # kept for --data's prompts
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and "other prompts" in done.stderr
    moved = [dict(r) for r in other]
    moved[3]["target"] = moved[3]["target"].rsplit("Action: ", 1)[0] + "Action: " + next(
        label for label in moved[3]["labels"] if label != expert[moved[3]["id"]])
    with pytest.raises(SystemExit, match=f"row {moved[3]['id']}: .*another expert's action"):
        navigator.same_states(rows, moved, tmp_path / "both")
    with pytest.raises(SystemExit, match="other states"):
        navigator.same_states(rows, other[1:], tmp_path / "both")


def test_runs_mode_reports_named_runs_with_their_expert_decisions(tmp_path):
    from mapgpt_local.navigator.agreement import run_choices

    rule, walk = tmp_path / "rule", tmp_path / "walk"
    assert cli("run", "--backend", "rule", "--output", rule, "--limit", "6", "--quiet") == 0
    assert cli("run", "--agent", "random", "--output", walk, "--limit", "4", "--quiet") == 0
    out = tmp_path / "runs.md"
    done = subprocess.run([sys.executable, str(REPO / "eval" / "navigator.py"), "runs", "--run", f"words={rule}",
                           f"walk={walk}", f"again={rule}", "--title", "Two runs", "--output", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    assert text.startswith("# Two runs") and "| words |" in text and "| walk |" in text
    assert "compared on the 4 episodes every run finished (finished: words 6, walk 4, again 6)" in text
    assert "differences are paired, per episode, against words;" in text  # the notes name runs as the rows do
    common = {json.loads(line)["instr_id"] for line in (walk / "preds.jsonl").open()}
    mine = [c for c in run_choices(rule) if c.instr_id in common]
    share = 100 * sum(c.expert for c in mine) / sum(c.decisions for c in mine)
    assert f"| again | {share:.1f} [" in text  # one folder under two names keeps both
    assert f"| words | {share:.1f} [" in text and "| Thought's move taken % | Thought's move the expert's % (by chance) |" in text
    assert "\n| walk |  |" not in text  # a random walk logs no decisions: named, not a blank row
    assert "Not in the decisions table (no step records to score): walk." in text
    for bad in ("words=", "=x"):  # NAME=PATH is checked by the one parser every mode shares
        done = subprocess.run([sys.executable, str(REPO / "eval" / "navigator.py"), "runs", "--run", bad],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and f"{bad!r}: give NAME=PATH" in done.stderr
    done = subprocess.run([sys.executable, str(REPO / "eval" / "navigator.py"), "runs", "--run", str(tmp_path / "none")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and "holds no finished episodes" in done.stderr


def test_training_mode_sets_runs_side_by_side_over_their_common_steps(tmp_path):
    """Two recorded training runs: only the setting that differs is named, speed and
    loss are over the steps both have, validation at the checkpoints both wrote."""
    def write(name, precision, seconds, n_steps, val_steps):
        folder = tmp_path / name
        (folder / "checkpoint").mkdir(parents=True)
        settings = {"data": "/d/train.jsonl", "seed": 0, "batch": 8, "steps": 250, "precision": precision}
        if precision == "float32":
            settings["decision_weight"] = 1.0  # the default a run written before the field has
        (folder / "settings.json").write_text(json.dumps(settings))
        history = {"steps": [{"step": i, "loss": 2.0 / i, "seconds": seconds, "tokens": 100}
                             for i in range(1, n_steps + 1)],
                   "validation": [{"step": v, "loss": 1.0 / v} for v in val_steps]}
        (folder / "checkpoint" / "history.json").write_text(json.dumps(history))
        return f"{name}={folder}"

    out = tmp_path / "t.md"
    done = subprocess.run([sys.executable, str(REPO / "eval" / "navigator.py"), "training", "--training",
                           write("f32", "float32", 36.0, 90, [15, 30, 45, 60, 75, 90]),
                           write("bf16", "bfloat16", 24.0, 30, [15, 30]), "--output", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    assert "Steps 1-30 of each run" in text
    mean_last = sum(2.0 / i for i in range(16, 31)) / 15
    assert f"| f32 | precision float32 | 30 | 36.0 | 800 | 2.000 | {mean_last:.3f} | unknown |" in text
    assert f"| bf16 | precision bfloat16 | 30 | 24.0 | 1200 | 2.000 | {mean_last:.3f} | unknown |" in text
    assert "| 15 | 0.0667 | 0.0667 |" in text and "| 30 | 0.0333 | 0.0333 |" in text and "| 45 |" not in text


def test_compare_asks_each_question_on_the_episodes_its_two_rows_share(tmp_path):
    """The questions table pairs two rows on the episodes both finished, whatever the
    other rows have: here the navigator's row (3 episodes) against the rule (21) and
    the random walk (5), with differences equal to ``report`` of the two runs."""
    from mapgpt_local.report import build_report, difference_cell

    rows = tmp_path / "rows" / "r2r"
    assert cli("run", "--backend", "rule", "--output", rows / "rule", "--quiet") == 0
    assert cli("run", "--agent", "random", "--output", rows / "random", "--limit", "5", "--quiet") == 0
    # a stand-in for the navigator's row: a run of another seed, so its walk differs
    assert cli("run", "--agent", "random", "--seed", "7", "--output", rows / "trained-map", "--limit", "3", "--quiet") == 0
    out = tmp_path / "table.md"
    done = subprocess.run([sys.executable, str(REPO / "eval" / "navigator.py"), "compare", "--map-adapter", "none.gguf",
                           "--tasks", "r2r", "--runs-dir", str(tmp_path / "rows"), "--no-run", "--output", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = {line.split(" | ")[0]: line for line in out.read_text().splitlines() if line.startswith("| the navigator")}
    assert set(lines) == {"| the navigator against the rule", "| the navigator against a random walk"}
    for question, other in (("| the navigator against the rule", "rule"), ("| the navigator against a random walk", "random")):
        expected = build_report([rows / other, rows / "trained-map"], samples=2000, seed=0).rows[1]
        cells = [c.strip() for c in lines[question].strip("|").split(" | ")]
        assert cells[1:3] == [f"trained-map − {other}", "3"]
        assert cells[3:] == [difference_cell(expected, k) for k in ("sr", "osr", "spl", "ne", "ndtw")]
        # first row minus second, by hand from the two runs' own per-episode scores
        sr = {name: {r["instr_id"]: 100.0 * float(r["scores"]["sr"]) for r in map(json.loads, (rows / name / "preds.jsonl").open())}
              for name in ("trained-map", other)}
        by_hand = sum(v - sr[other][e] for e, v in sr["trained-map"].items()) / 3
        assert cells[3].startswith(f"{by_hand:+.1f} [")
    # a row left out of the table by --only is still asked its questions
    done = subprocess.run([sys.executable, str(REPO / "eval" / "navigator.py"), "compare", "--map-adapter", "none.gguf",
                           "--tasks", "r2r", "--runs-dir", str(tmp_path / "rows"), "--no-run", "--only", "rule,random",
                           "--output", str(out)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    assert "| trained, map |" not in text and "compared on the 5 episodes" in text
    assert "| the navigator against the rule | trained-map − rule | 3 |" in text


def test_training_prompts_are_the_prompts_run_sends(tmp_path):
    """The same states rendered by make-data and by run (replaying the executed
    answers): system and user messages equal byte for byte, in every variant."""
    rows = make_demo_data(tmp_path / "data", "--detour", "0.3", "--variants", "map,no-map,no-planning")
    assert {r["executed"] for r in rows if r["variant"] == "map"} == {"expert", "detour"}
    for variant, flags in (("map", []), ("no-map", ["--no-map"]), ("no-planning", ["--no-planning"])):
        mine = sorted((r for r in rows if r["variant"] == variant), key=lambda r: (r["episode"], r["step"]))
        script = {}
        for r in mine:
            script.setdefault(r["episode"], []).append(r["executed_answer"] or r["target"])
        (tmp_path / "s.json").write_text(json.dumps(script))
        out = tmp_path / f"run-{variant}"
        assert cli("run", "--backend", "scripted", "--script", tmp_path / "s.json", "--output", out, "--quiet",
                   *flags) == 0
        for episode, answers in script.items():
            log = json.loads((out / "episodes" / f"{episode}.json").read_text())
            steps = [r for r in mine if r["episode"] == episode]
            assert len(log["steps"]) == len(steps) == len(answers)
            for record, row in zip(log["steps"], steps):
                assert record["prompt"] == row["messages"][1]["content"]
                assert log["system"] == row["messages"][0]["content"]


def test_every_target_parses_under_the_run_time_constraint(tmp_path):
    rows = make_demo_data(tmp_path / "data", "--variants", "map,no-planning", "--thought-chars", "300",
                          "--planning-chars", "200")
    for row in rows:
        planning = row["variant"] != "no-planning"
        c = AnswerConstraint(labels=tuple(row["labels"]), planning=planning, thought_chars=300, planning_chars=200)
        assert re.fullmatch(render_regex(c), row["target"]), row["target"]
        parsed = parse_answer(row["target"], list(row["labels"]))
        assert parsed.ok and len(parsed.thought) <= 300 and len(parsed.planning) <= 200
        assert len(parsed.distance) <= c.distance_chars
        assert bool(parsed.planning) == planning
    json_rows = make_demo_data(tmp_path / "json", "--variants", "map", "--response-format", "json")
    for row in json_rows:
        answer = json.loads(row["target"])
        assert list(answer) == ["Thought", "New Planning", "Action"] and answer["Action"] in row["labels"]
        assert not re.search(r'["\\]', answer["Thought"] + answer["New Planning"])


def test_make_data_is_deterministic_and_holds_out_scans(tmp_path):
    a = (tmp_path / "a")
    make_demo_data(a, "--seed", "3")
    make_demo_data(tmp_path / "b", "--seed", "3")
    assert (a / "train.jsonl").read_bytes() == (tmp_path / "b" / "train.jsonl").read_bytes()
    summary = json.loads((a / "summary.json").read_text())
    assert summary["rows"]["train/map"] == summary["rows"]["train/no-map"] > 0
    assert summary["tokens"]["target"]["max"] > 0
    # the demo house is one scan: holding it out leaves nothing to train on
    assert cli("make-data", "--backend", "rule", "--output", tmp_path / "c", "--holdout-scans", "1", "--quiet") == 2


def test_make_data_refuses_val_unseen_scans(real_data, tmp_path, capsys):
    assert cli("make-data", "--dataset", "r2r", "--data-dir", real_data.root, "--split", "val_unseen",
               "--backend", "rule", "--output", tmp_path / "x", "--quiet") == 2
    assert "val_unseen judges" in capsys.readouterr().err
    from mapgpt_local.data import load_episodes
    from mapgpt_local.errors import MapGPTError
    from mapgpt_local.navigator.make_data import check_scans

    unseen = load_episodes(real_data, "r2r", "val_unseen")[:2]
    with pytest.raises(MapGPTError, match="val-unseen scans"):
        check_scans(real_data, load_episodes(real_data, "r2r", "train")[:3] + unseen)


def test_make_data_on_real_train_scans(real_data, tmp_path):
    assert cli("make-data", "--dataset", "r2r", "--data-dir", real_data.root, "--per-scene", "1", "--limit", "12",
               "--holdout-scans", "2", "--backend", "rule", "--output", tmp_path / "d", "--quiet") == 0
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert len(summary["holdout_scans"]) == 2 and not set(summary["holdout_scans"]) & set(summary["train_scans"])
    held = read_rows(tmp_path / "d" / "heldout.jsonl")
    assert held and {r["scan"] for r in held} <= set(summary["holdout_scans"])


# --- training ----------------------------------------------------------------

def test_batch_order_depends_only_on_seed_and_step():
    steps = [batch_rows(10, 4, k, seed=1) for k in range(5)]
    flat = [i for s in steps for i in s]
    assert sorted(flat[:10]) == list(range(10)) and sorted(flat[10:20]) == list(range(10))
    assert batch_rows(10, 4, 3, seed=1) == steps[3] and batch_rows(10, 4, 3, seed=2) != steps[3]


def test_shared_prefix_leaves_each_prompt_its_last_token():
    a = Sample("a", (1, 2, 3, 4), (9,))
    b = Sample("b", (1, 2, 3, 5, 6), (9,))
    assert shared_prefix([a, b]) == 3 and shared_prefix([a]) == 3 and shared_prefix([a, Sample("c", (7,), (9,))]) == 0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    require("torch", "transformers", "peft", extra="train")
    from tiny_models import build_sliding_window_model

    import torch
    from transformers import AutoModelForCausalLM

    root = tmp_path_factory.mktemp("nav")
    model = build_sliding_window_model(root / "model")
    # a random 0.02-scale (tied) output layer keeps every logit near 0, so no adapter
    # could lower the loss much: widen it
    weights = AutoModelForCausalLM.from_pretrained(model)
    with torch.no_grad():
        weights.get_input_embeddings().weight.mul_(25.0)
    weights.save_pretrained(model)
    data = root / "data"
    assert cli("make-data", "--backend", "transformers", "--model", model, "--output", data, "--quiet",
               "--limit", "4") == 0
    return model, data


def _load(model_dir):
    from mapgpt_local.llm import hf
    from mapgpt_local.llm.registry import ModelRegistry

    return hf.load_for_training(ModelRegistry.load().resolve(str(model_dir), backend="transformers"))


def test_cached_prefix_loss_equals_the_full_forward(tiny):
    """The shared prefix evaluated once (past the sliding window of 16) gives the loss
    of each sample's own full forward pass."""
    import torch

    from mapgpt_local.navigator.loss import AnswerLoss
    from mapgpt_local.navigator.samples import encode, load_rows

    model_dir, data = tiny
    model, engine = _load(model_dir)
    samples = encode(load_rows(data / "train.jsonl", "map")[:3], engine)
    assert shared_prefix(samples) > 16
    got = AnswerLoss(model).batch(samples, backward=False)
    loss, n = got.loss, got.tokens
    want = 0.0
    with torch.no_grad():
        for s in samples:
            logits = model(input_ids=torch.tensor([list(s.prompt) + list(s.target)])).logits[0]
            at = logits[len(s.prompt) - 1: -1]
            want += float(torch.nn.functional.cross_entropy(at, torch.tensor(s.target), reduction="sum"))
    assert n == sum(len(s.target) for s in samples)
    assert loss == pytest.approx(want, rel=1e-4)


def load_stop_openings_script():
    """eval/stop_openings.py as a module (it reads eval/navigator.py beside it)."""
    import importlib.util

    sys.path.insert(0, str(REPO / "eval"))
    spec = importlib.util.spec_from_file_location("stop_openings_script", REPO / "eval" / "stop_openings.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stop_openings_finds_the_decision_words_of_both_thought_styles():
    openings = load_stop_openings_script()
    full = "Thought: Done so far: 'go up'. I have followed the whole instruction and reached the destination."
    assert openings.opening_prefix(full + "\nAction: A") == ("Thought: Done so far: 'go up'. ", True)
    short = "Thought: Next: 'turn left'. So I go forward to Place 2: <a hall>.\nAction: B"
    assert openings.opening_prefix(short) == ("Thought: ", False)
    with pytest.raises(MapGPTError, match="opens neither"):
        openings.opening_prefix("Thought: I am at the destination, but stop is not offered yet.\nAction: A")
    with pytest.raises(MapGPTError, match="Thought:"):
        openings.opening_prefix("Action: A")
    assert openings.opens_with_stop(full) and not openings.opens_with_stop(short)
    assert not openings.opens_with_stop("Thought: Next: 'stop once I have followed the whole instruction'.")
    assert not openings.opens_with_stop("Thought: I am at the destination, but stop is not offered yet.")


def test_stop_openings_margin_is_the_two_openings_log_probability_apart(tiny, tmp_path):
    """Each state's margin is log p(stop opening) - log p(move opening) of a full
    forward pass over the prompt and that text; the margins are kept and resumed, a
    file of another adapter refused; the expert's labels on the make-data rows are
    found from their Thoughts, and the script's table counts them."""
    import torch

    openings = load_stop_openings_script()
    model_dir, data = tiny
    model, engine = _load(model_dir)
    model.eval()
    rows = openings.stop_states(read_rows(data / "train.jsonl"))
    rows = [r for r in rows if r["variant"] == "map"]
    navigator = load_navigator_script()
    for r in rows:  # the Thought says stop exactly where the label is the stop option
        stop = next(o.label for o in navigator.row_offered(r) if o.kind == "stop")
        assert openings.opening_prefix(r["target"])[1] == (parse_answer(r["target"], list(r["labels"])).action == stop)
    assert any(openings.opening_prefix(r["target"])[1] for r in rows)
    assert not all(openings.opening_prefix(r["target"])[1] for r in rows)
    rows = rows[:3]
    header = {"adapter": None, "rows": "x"}
    kept = tmp_path / "openings" / "base.jsonl"
    got = {i: d["margin"] for i, d in openings.margins(lambda: (model, engine), rows, kept, header,
                                                          progress=False).items()}

    def log_p(prompt, answer):
        with torch.no_grad():
            logits = model(input_ids=torch.tensor([list(prompt) + list(answer)])).logits[0].float()
        at = torch.log_softmax(logits[len(prompt) - 1: -1], -1)
        return float(at[torch.arange(len(answer)), torch.tensor(answer)].sum())

    for r in rows:
        stop, move = openings.opening_samples(r, engine)
        assert stop.target != move.target
        want = log_p(stop.prompt, stop.target) - log_p(move.prompt, move.target)
        assert got[r["id"]] == pytest.approx(want, abs=1e-3)
    assert len(kept.read_text().splitlines()) == 1 + len(rows)

    def unloadable():
        raise AssertionError("every margin is kept: nothing to load")

    again = openings.margins(unloadable, rows, kept, header, progress=False)
    assert {i: d["margin"] for i, d in again.items()} == pytest.approx(got, abs=1e-4)
    assert all(d["seconds"] > 0 for d in again.values())
    with pytest.raises(SystemExit, match="another adapter"):
        openings.margins(lambda: (model, engine), rows, kept, {**header, "adapter": "other.gguf"}, progress=False)

    # the states tool's answers beside: here the expert's own, so its counts are the expert's
    every = openings.stop_states([r for r in read_rows(data / "train.jsonl") if r["variant"] == "map"])
    n_stop = sum(openings.opening_prefix(r["target"])[1] for r in every)
    answers = tmp_path / "states"
    answers.mkdir()
    lines = [json.dumps({"run_flags": [], "lora_sha256": None})]
    lines += [json.dumps({"id": r["id"], "chosen": parse_answer(r["target"], list(r["labels"])).action,
                          "text": r["target"]}) for r in every]
    (answers / "base.jsonl").write_text("\n".join(lines) + "\n")
    page = tmp_path / "openings.md"
    command = [sys.executable, str(REPO / "eval" / "stop_openings.py"), "--data", data, "--file", "train.jsonl",
               "--model", model_dir, "--adapter", "base", "--threads", "1", "--runs-dir", tmp_path / "runs",
               "--answers", answers, "--output", page, "--quiet"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    text = page.read_text()
    assert f"at the expert's {n_stop} stops | ... where it moves (of {len(every) - n_stop})" in text
    row = next(line for line in text.splitlines() if line.startswith("| base (`no adapter`) |"))
    assert row.split(" | ")[5:7] == [f"{n_stop}, 0", f"{n_stop}, 0"]
    lines[0] = json.dumps({"run_flags": [], "lora_sha256": "0" * 64})
    (answers / "base.jsonl").write_text("\n".join(lines) + "\n")
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode != 0 and "answers are of the adapter" in done.stderr


def test_decision_spans_are_the_chosen_place_and_the_action_letter():
    from mapgpt_local.navigator.samples import decision_spans, tokens_in

    text = ("Thought: Next: 'walk past the table'. So I turn left to Place 12: <table>.\nDistance: 3.0 m\n"
            "New Planning: turn left to Place 12, then 'stop'.\nAction: C")
    places, letter = decision_spans(text)
    assert [text[a:b] for a, b in places] == ["12", "12"] and text[slice(*letter)] == "C"
    as_json = '{"Thought": "So I go up to Place 3.", "New Planning": "Place 3, then stop.", "Action": "AB"}'
    places, letter = decision_spans(as_json)
    assert [as_json[a:b] for a, b in places] == ["3", "3"] and as_json[slice(*letter)] == "AB"
    with pytest.raises(MapGPTError, match="no action letter"):
        decision_spans("Thought: nothing chosen")
    assert tokens_in([(0, 3), (3, 5), (5, 9)], [(4, 6)]) == (1, 2)


def _random_lora(model, model_dir, data):
    """``model`` with a seeded rank-4 LoRA of random nonzero weights (so every LoRA
    weight has a gradient), and the settings it was made with."""
    import torch

    from mapgpt_local.navigator.adapter import attach_lora, trainable
    from mapgpt_local.navigator.settings import settings_for

    settings = settings_for(data / "train.jsonl", Path(model_dir), rank=4)
    torch.manual_seed(0)
    model = attach_lora(model, settings)
    with torch.no_grad():
        for p in trainable(model):
            p.normal_(0, 0.05)
    return model, settings


def test_decision_weight_scales_the_choices_share_of_the_gradient(tiny):
    """The choice's tokens are the place number and the letter, their summed loss is
    the full forward's there, the teacher-forced action accuracy counts the rows whose
    letter is the argmax, and W weighs them: the gradient at W is
    (grad sum_all + (W-1) grad sum_choice) / (T + (W-1) D), from the gradients at 1 and 3."""
    import torch

    from mapgpt_local.navigator.adapter import trainable
    from mapgpt_local.navigator.loss import AnswerLoss
    from mapgpt_local.navigator.samples import encode, load_rows

    model_dir, data = tiny
    model, engine = _load(model_dir)
    rows = load_rows(data / "train.jsonl", "map")[:2]
    samples = encode(rows, engine)
    for row, s in zip(rows, samples):
        assert engine.tokenizer.decode([s.target[i] for i in s.action]).strip() == row["target"].rsplit("Action: ", 1)[1]
        place = re.search(r"Place (\d+)", row["target"]).group(1)
        assert place in engine.tokenizer.decode([s.target[i] for i in s.decision if i not in s.action])
    model, _ = _random_lora(model, model_dir, data)

    def grads(weight):
        got = AnswerLoss(model, decision_weight=weight).batch(samples, backward=True)
        out = [p.grad.clone() for p in trainable(model)]
        model.zero_grad(set_to_none=True)
        return got, out

    want_choice, right = 0.0, 0
    with torch.no_grad():
        for s in samples:
            logits = model(input_ids=torch.tensor([list(s.prompt) + list(s.target)])).logits[0][len(s.prompt) - 1: -1]
            ce = torch.nn.functional.cross_entropy(logits, torch.tensor(s.target), reduction="none")
            want_choice += float(ce[list(s.decision)].sum())
            right += all(int(logits[i].argmax()) == s.target[i] for i in s.action)
    got, g1 = grads(1.0)
    _, g3 = grads(3.0)
    _, g5 = grads(5.0)
    T, D = got.tokens, got.decision_tokens
    assert D == sum(len(s.decision) for s in samples) and 0 < D < T
    assert got.decision_loss == pytest.approx(want_choice, rel=1e-4) and got.actions_right == right and got.rows == 2
    for a1, a3, a5 in zip(g1, g3, g5):
        every = a1 * T
        choice = (a3 * (T + 2 * D) - every) / 2
        assert torch.allclose(a5, (every + 4 * choice) / (T + 4 * D), rtol=1e-3, atol=1e-6)
    assert not all(torch.allclose(a, b, rtol=1e-3, atol=1e-6) for a, b in zip(g1, g5))


def test_stop_weight_weighs_the_rows_where_the_expert_stops(tiny, tmp_path):
    """A row is a stop row when its target's letter is its prompt's stop option (the
    expert's Thought says so in those rows only); W weighs all its answer tokens: the
    gradient at W is (grad sum_moves + W grad sum_stops) / (T_moves + W T_stops), from
    the gradients at 1 and 3; the losses reported stay unweighted, a batch without a
    stop row is unchanged, and the weight is part of a run's identity."""
    import torch

    from mapgpt_local.navigator.adapter import trainable
    from mapgpt_local.navigator.expert import STOP_OPENING
    from mapgpt_local.navigator.loss import AnswerLoss
    from mapgpt_local.navigator.samples import encode, load_rows
    from mapgpt_local.navigator.settings import check_settings, settings_for

    model_dir, data = tiny
    model, engine = _load(model_dir)
    rows = load_rows(data / "train.jsonl", "map")
    samples = encode(rows, engine)
    assert [s.stop for s in samples] == [STOP_OPENING in r["target"] for r in rows]
    stops = [s for s in samples if s.stop]
    moves = [s for s in samples if not s.stop]
    assert stops and len(moves) >= 2
    model, settings = _random_lora(model, model_dir, data)

    def grads(batch, weight):
        got = AnswerLoss(model, prompt_gradient=False, stop_weight=weight).batch(batch, backward=True)
        out = [p.grad.clone() for p in trainable(model)]
        model.zero_grad(set_to_none=True)
        return got, out

    batch = [moves[0], stops[0]]
    got1, g1 = grads(batch, 1.0)
    got3, g3 = grads(batch, 3.0)
    got5, g5 = grads(batch, 5.0)
    assert got1.loss == pytest.approx(got5.loss, rel=1e-5) and got1.tokens == got5.tokens
    t_move, t_stop = len(moves[0].target), len(stops[0].target)
    for a1, a3, a5 in zip(g1, g3, g5):
        stop_sum = (a3 * (t_move + 3 * t_stop) - a1 * (t_move + t_stop)) / 2
        move_sum = a1 * (t_move + t_stop) - stop_sum
        assert torch.allclose(a5, (move_sum + 5 * stop_sum) / (t_move + 5 * t_stop), rtol=1e-3, atol=1e-6)
    assert not all(torch.allclose(a, b, rtol=1e-3, atol=1e-6) for a, b in zip(g1, g5))
    _, m1 = grads(moves[:2], 1.0)
    _, m5 = grads(moves[:2], 5.0)
    assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-8) for a, b in zip(m1, m5))

    check_settings(tmp_path / "run", settings)
    with pytest.raises(MapGPTError, match="stop_weight"):
        check_settings(tmp_path / "run", settings_for(data / "train.jsonl", Path(model_dir), rank=4, stop_weight=3.0))


def test_answer_only_gradient_keeps_the_losses_and_stops_at_the_prompt(tiny, tmp_path):
    """Without the prompt's gradient the losses are the default's, and the gradient is
    the one of the answer tokens read against the prompt's cache taken as constant
    (a full forward of the peft model, written here independently), which is not the
    default's; the setting is part of a run's identity."""
    import inspect

    import torch

    from mapgpt_local.navigator.adapter import trainable
    from mapgpt_local.navigator.loss import AnswerLoss
    from mapgpt_local.navigator.samples import encode, load_rows
    from mapgpt_local.navigator.settings import check_settings, settings_for

    model_dir, data = tiny
    model, engine = _load(model_dir)
    samples = encode(load_rows(data / "train.jsonl", "map")[:2], engine)
    assert all(len(s.prompt) - 1 > shared_prefix(samples) for s in samples)
    model, settings = _random_lora(model, model_dir, data)

    def grads(**kwargs):
        got = AnswerLoss(model, **kwargs).batch(samples, backward=True)
        out = [p.grad.clone() for p in trainable(model)]
        model.zero_grad(set_to_none=True)
        return got, out

    full, g_full = grads()
    answer, g_answer = grads(prompt_gradient=False)
    assert answer.loss == pytest.approx(full.loss, rel=1e-5) and answer.tokens == full.tokens
    assert answer.decision_loss == pytest.approx(full.decision_loss, rel=1e-5)
    assert answer.actions_right == full.actions_right
    total = sum(len(s.target) for s in samples)
    # the cache keyword was renamed in transformers 5
    keyword = "cache" if "cache" in inspect.signature(model.get_base_model().forward).parameters else "past_key_values"
    for s in samples:
        with torch.no_grad():
            out = model(input_ids=torch.tensor([list(s.prompt[:-1])]), use_cache=True)
        cache = out.get("cache") or out.get("past_key_values")
        logits = model(input_ids=torch.tensor([[s.prompt[-1], *s.target[:-1]]]), **{keyword: cache}).logits[0]
        (torch.nn.functional.cross_entropy(logits, torch.tensor(s.target), reduction="sum") / total).backward()
    g_want = [p.grad.clone() for p in trainable(model)]
    model.zero_grad(set_to_none=True)
    assert all(torch.allclose(a, b, rtol=1e-3, atol=1e-7) for a, b in zip(g_answer, g_want))
    assert not all(torch.allclose(a, b, rtol=1e-3, atol=1e-7) for a, b in zip(g_answer, g_full))

    check_settings(tmp_path / "run", settings)
    with pytest.raises(MapGPTError, match="prompt_gradient"):
        check_settings(tmp_path / "run", settings_for(data / "train.jsonl", Path(model_dir), rank=4,
                                                      prompt_gradient=False))


def test_precision_auto_reads_the_cpu_flags_and_keeps_a_resumed_runs(tmp_path):
    from mapgpt_local.navigator.precision import choose_precision, cpu_flags

    x86 = tmp_path / "x86"
    x86.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma f16c\n\nprocessor\t: 1\n"
                   "flags\t\t: fpu sse2 avx avx2 fma f16c avx512f avx512_bf16\n")
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n")
    assert {"avx2", "avx512_bf16"} <= cpu_flags(x86) and "bf16" in cpu_flags(arm)
    assert cpu_flags(tmp_path / "missing") == frozenset()
    avx2 = {"avx", "avx2", "fma", "avx512f"}
    assert choose_precision("auto", avx2) == ("float32", None)
    assert choose_precision("auto", cpu_flags(x86)) == ("bfloat16", None)
    assert choose_precision("auto", cpu_flags(arm)) == ("bfloat16", None)
    assert choose_precision("auto", cpu_flags(tmp_path / "missing")) == ("float32", None)
    assert choose_precision("auto", cpu_flags(x86), recorded="float32") == ("float32", None)
    kept, warning = choose_precision("auto", avx2, recorded="bfloat16")
    assert kept == "bfloat16" and "resumed" in warning and "avx512_bf16" in warning
    forced, warning = choose_precision("bfloat16", avx2)
    assert forced == "bfloat16" and "--precision bfloat16" in warning
    assert choose_precision("float32", cpu_flags(x86)) == ("float32", None)
    with pytest.raises(ValueError, match="float16"):
        choose_precision("float16", avx2)


def _train(model_dir, data, out, *extra):
    return cli("train", "--model", model_dir, "--data", data, "--output", out, "--batch", "2",
               "--checkpoint-every", "2", "--quiet", "--threads", "1", *extra)


def _adapter(out):
    from safetensors.numpy import load_file

    return load_file(str(out / "adapter" / "adapter_model.safetensors"))


def test_training_lowers_the_loss_on_a_fixed_batch(tiny, tmp_path):
    model_dir, data = tiny
    out = tmp_path / "t"
    assert _train(model_dir, data, out, "--steps", "12", "--max-rows", "2", "--lr", "0.05", "--rank", "16") == 0
    history = json.loads((out / "checkpoint" / "history.json").read_text())["steps"]
    assert len(history) == 12 and history[-1]["loss"] < 0.8 * history[0]["loss"], [h["loss"] for h in history]
    assert (out / "loss.png").stat().st_size > 1000
    meta = json.loads((out / "adapter" / "training.json").read_text())
    assert meta["settings"]["steps"] == 12 and meta["code"]["version"]
    from mapgpt_local.navigator.precision import choose_precision, cpu_flags

    assert meta["settings"]["precision"] == choose_precision("auto", cpu_flags())[0]
    assert [p["piece"] for p in meta["pieces_code"]] == [1] and meta["pieces_code"][0]["from_step"] == 0
    from importlib import metadata

    assert meta["pieces_code"][0]["libraries"] == {name: metadata.version(name) for name in ("torch", "transformers", "peft")}
    assert _train(model_dir, data, out, "--steps", "12", "--max-rows", "3") == 2  # other settings: refused


def test_stopped_and_resumed_training_ends_with_the_same_adapter(tiny, tmp_path):
    """Stopped inside its warmup and resumed: the rates come from the step, so the
    adapter is the uninterrupted run's (and the warmup changes it)."""
    model_dir, data = tiny
    whole, pieces, steady = tmp_path / "whole", tmp_path / "pieces", tmp_path / "steady"
    assert _train(model_dir, data, whole, "--steps", "6", "--warmup", "4", "--precision", "float32") == 0
    assert _train(model_dir, data, pieces, "--steps", "6", "--warmup", "4", "--stop-at", "3",
                  "--precision", "float32") == 0
    assert not (pieces / "adapter").exists()
    import shutil

    moved = tmp_path / "elsewhere" / "data"  # the same files in another folder: the run resumes from there
    shutil.copytree(data, moved)
    assert _train(model_dir, moved, pieces, "--steps", "6") == 2  # without its warmup: other settings, refused
    # --precision auto keeps the recorded float32
    assert _train(model_dir, moved, pieces, "--steps", "6", "--warmup", "4") == 0
    a, b = _adapter(whole), _adapter(pieces)
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    assert json.loads((whole / "settings.json").read_text())["warmup"] == 4
    assert _train(model_dir, data, steady, "--steps", "6", "--precision", "float32") == 0
    c = _adapter(steady)
    assert any((a[k] != c[k]).any() for k in a)
    assert json.loads((pieces / "train.json").read_text())["pieces"] == 2
    rows = (moved / "train.jsonl").read_text().splitlines()
    (moved / "train.jsonl").write_text("\n".join(rows[1:]) + "\n")
    # other rows under the same name: refused (with the run's own --warmup, so only the rows differ)
    assert _train(model_dir, moved, pieces, "--steps", "6", "--warmup", "4") == 2


def test_learning_rate_rises_over_the_warmup_then_holds():
    from mapgpt_local.navigator.settings import learning_rate

    rates = [learning_rate(0.1, 4, step) for step in range(7)]
    assert rates == pytest.approx([0.02, 0.04, 0.06, 0.08, 0.1, 0.1, 0.1])
    assert [learning_rate(0.1, 0, step) for step in range(3)] == [0.1, 0.1, 0.1]


def test_killed_training_resumes_to_the_same_adapter(tiny, tmp_path):
    """SIGKILL after the first checkpoint, wherever the next step is, then resume."""
    model_dir, data = tiny
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert _train(model_dir, data, whole, "--steps", "8") == 0
    args = [sys.executable, "-m", "mapgpt_local", "train", "--model", str(model_dir), "--data", str(data),
            "--output", str(killed), "--batch", "2", "--checkpoint-every", "2", "--quiet",
            "--threads", "1", "--steps", "8"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 180
    while not (killed / "checkpoint" / "state.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    assert (killed / "checkpoint").exists() and not (killed / "adapter").exists()
    assert _train(model_dir, data, killed, "--steps", "8") == 0
    a, b = _adapter(whole), _adapter(killed)
    assert all((a[k] == b[k]).all() for k in a)


def test_training_continues_from_an_adapter_on_several_data_folders(tiny, tmp_path):
    """--init-adapter starts from a trained LoRA (its first loss is the one that
    adapter reaches, below a fresh start's); several --data folders train on all
    their rows, and both join the settings a resume must match."""
    model_dir, data = tiny
    fixed = ("--max-rows", "2", "--lr", "0.05", "--rank", "16", "--checkpoint-every", "4")
    first, fresh, second = tmp_path / "first", tmp_path / "fresh", tmp_path / "second"
    assert _train(model_dir, data, first, "--steps", "8", *fixed) == 0
    assert _train(model_dir, data, fresh, "--steps", "1", *fixed) == 0
    assert _train(model_dir, data, second, "--steps", "1", "--init-adapter", first / "adapter", *fixed) == 0

    def losses(out):
        return [h["loss"] for h in json.loads((out / "checkpoint" / "history.json").read_text())["steps"]]

    assert losses(fresh)[0] == pytest.approx(losses(first)[0], rel=1e-5)
    assert losses(second)[0] < min(losses(first))
    settings = json.loads((second / "settings.json").read_text())
    assert settings["init_adapter"] == str((first / "adapter").resolve()) and len(settings["init_sha256"]) == 64
    assert _train(model_dir, data, second, "--steps", "1", *fixed) == 2  # a resume without it: refused
    assert _train(model_dir, data, tmp_path / "r", "--steps", "1", "--init-adapter", first / "adapter",
                  "--max-rows", "2", "--rank", "8") == 2  # the adapter's rank is 16

    both = tmp_path / "both"
    assert cli("train", "--model", model_dir, "--data", data, data, "--output", both, "--batch", "2",
               "--steps", "1", "--quiet", "--threads", "1") == 0
    settings = json.loads((both / "settings.json").read_text())
    assert settings["data"] == [str((data / "train.jsonl").resolve())] * 2 and len(settings["data_sha256"]) == 2
    from mapgpt_local.navigator.settings import TrainSettings
    from mapgpt_local.navigator.samples import load_rows, training_rows

    one = load_rows(data / "train.jsonl", "map")
    rows = training_rows(TrainSettings(**{**settings, "data": tuple(settings["data"]),
                                          "data_sha256": tuple(settings["data_sha256"]),
                                          "targets": tuple(settings["targets"])}))
    assert [r["id"] for r in rows] == [r["id"] for r in one] * 2


# --- the adapter in the run ------------------------------------------------

@pytest.fixture(scope="module")
def tiny_lora(tmp_path_factory):
    """A tiny llama GGUF, a random non-zero peft LoRA on it, and the LoRA exported."""
    require("llama_cpp", extra="llama")
    torch = require("torch", "transformers", "peft", "gguf", extra="train")
    from peft import LoraConfig, get_peft_model
    from transformers import AutoModelForCausalLM

    import tiny_gguf

    root = tmp_path_factory.mktemp("lora")
    base = tiny_gguf.write_text_model(root / "tiny.gguf")
    torch.manual_seed(0)
    model = AutoModelForCausalLM.from_pretrained(root, gguf_file="tiny.gguf", dtype=torch.float32)
    config = LoraConfig(r=4, lora_alpha=8, init_lora_weights=False,
                        target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"])
    peft_model = get_peft_model(model, config)
    with torch.no_grad():
        for name, p in peft_model.named_parameters():
            if "lora_" in name:
                p.mul_(3.0)
    peft_model.save_pretrained(root / "adapter")
    assert cli("export-lora", root / "adapter", "--base", base, "--output", root / "adapter.gguf") == 0
    assert cli("export-lora", root / "adapter", "--base", base, "--output", root / "adapter16.gguf",
               "--dtype", "f16") == 0
    assert (root / "adapter16.gguf").stat().st_size < 0.6 * (root / "adapter.gguf").stat().st_size
    return base, peft_model, root / "adapter.gguf"


def test_lora_gguf_round_trip_llama_cpp_against_peft(tiny_lora):
    """llama.cpp with the exported adapter and transformers with peft give the same
    logits (q/k rows permuted as llama.cpp's converter stores them)."""
    import numpy as np
    import torch

    from mapgpt_local.llm.llama_cpp.capi import Weights
    from mapgpt_local.llm.llama_cpp.context import SequenceContext

    base, peft_model, lora = tiny_lora
    tokens = [1, 300, 310, 320, 305, 340, 299, 350]
    with torch.no_grad():
        want = peft_model(input_ids=torch.tensor([tokens])).logits[0].numpy()
        with peft_model.disable_adapter():
            plain = peft_model(input_ids=torch.tensor([tokens])).logits[0].numpy()
    weights = Weights(base)

    def llama_logits(adapter):
        sequence = SequenceContext(weights, 1, 128, 1, lora=adapter).sequences[0]
        out = []
        for t in tokens:
            sequence.evaluate([t])
            out.append(sequence.logits())
        return np.array(out)

    assert np.abs(llama_logits(None) - plain).max() < 0.01
    got = llama_logits(weights.lora(lora))
    assert np.abs(want - plain).max() > 5  # the adapter matters
    assert np.abs(got - want).max() < 0.05
    half = llama_logits(weights.lora(lora.with_name("adapter16.gguf")))
    assert np.abs(half - want).max() < 0.1


def test_transformers_takes_the_lora_gguf_back(tiny_lora, tmp_path):
    """The exported GGUF applied through peft in the transformers backend gives the
    logits of the peft adapter it came from (q/k rows permuted back)."""
    import numpy as np
    import torch
    from transformers import AutoModelForCausalLM

    from mapgpt_local.llm.hf import with_adapter

    base, peft_model, lora = tiny_lora
    tokens = torch.tensor([[1, 300, 310, 320, 305, 340, 299, 350]])
    with torch.no_grad():
        want = peft_model(input_ids=tokens).logits[0].numpy()
    for adapter, tolerance in ((lora, 1e-4), (lora.with_name("adapter16.gguf"), 0.1)):
        fresh = AutoModelForCausalLM.from_pretrained(base.parent, gguf_file=base.name, dtype=torch.float32)
        with torch.no_grad():
            got = with_adapter(fresh, adapter)(input_ids=tokens).logits[0].numpy()
        assert np.abs(got - want).max() < tolerance


def test_a_training_can_start_from_the_lora_gguf(tiny_lora, tmp_path):
    """The exported GGUF and the peft folder it came from start a training at the
    same LoRA weights (the peft adapter's logits); another rank is refused."""
    import numpy as np
    import torch
    from transformers import AutoModelForCausalLM

    from mapgpt_local.errors import MapGPTError
    from mapgpt_local.navigator.settings import TrainSettings
    from mapgpt_local.navigator.adapter import attach_lora, initial_lora, load_initial_lora

    base, peft_model, lora = tiny_lora
    tokens = torch.tensor([[1, 300, 310, 320, 305, 340, 299, 350]])
    with torch.no_grad():
        want = peft_model(input_ids=tokens).logits[0].numpy()
    settings = TrainSettings(data="", data_sha256="", model="", model_sha256="", rank=4, alpha=8)
    for adapter in (lora, lora.parent / "adapter"):
        fresh = AutoModelForCausalLM.from_pretrained(base.parent, gguf_file=base.name, dtype=torch.float32)
        state = initial_lora(fresh, adapter, settings)
        model = attach_lora(fresh, settings)
        load_initial_lora(model, state, str(adapter))
        with torch.no_grad():
            got = model(input_ids=tokens).logits[0].numpy()
        assert np.abs(got - want).max() < 1e-4, adapter
    fresh = AutoModelForCausalLM.from_pretrained(base.parent, gguf_file=base.name, dtype=torch.float32)
    with pytest.raises(MapGPTError, match="rank 4"):
        initial_lora(fresh, lora, TrainSettings(data="", data_sha256="", model="", model_sha256="", rank=8))


def test_run_with_lora_is_exact_across_parallel_and_joins_the_identity(tiny_lora, tmp_path):
    base, _, lora = tiny_lora
    common = ["run", "--model", base, "--lora", lora, "--limit", "3", "--max-actions", "3", "--quiet",
              "--thought-chars", "20", "--planning-chars", "20", "--max-tokens", "64"]
    assert cli(*common, "--output", tmp_path / "one") == 0
    assert cli(*common, "--parallel", "3", "--output", tmp_path / "three") == 0
    rows = [sorted(json.loads(l)["trajectory"] for l in (tmp_path / d / "preds.jsonl").read_text().splitlines())
            for d in ("one", "three")]
    assert rows[0] == rows[1]
    for d in ("one", "three"):
        answers = {}
        for f in sorted((tmp_path / d / "episodes").iterdir()):
            answers[f.name] = [s["raw"] for s in json.loads(f.read_text())["steps"]]
        if d == "one":
            first = answers
    assert answers == first
    config = json.loads((tmp_path / "one" / "config.json").read_text())
    from mapgpt_local.identity import file_digest

    assert config["lora_digest"] == file_digest(lora)
    assert cli("run", "--model", base, "--limit", "1", "--max-actions", "2", "--quiet", "--thought-chars", "20",
               "--planning-chars", "20", "--max-tokens", "64", "--output", tmp_path / "plain") == 0
    plain = json.loads((tmp_path / "plain" / "episodes" / sorted(first)[0]).read_text())["steps"][0]["raw"]
    assert plain != first[sorted(first)[0]][0]  # the adapter changed the answer


def test_lora_refused_where_it_cannot_apply(tmp_path, capsys):
    assert cli("run", "--backend", "openai", "--base-url", "http://127.0.0.1:9/v1", "--lora", tmp_path / "x.gguf",
               "--limit", "1", "--quiet", "--output", tmp_path / "r") == 2
    assert "llama-server --lora" in capsys.readouterr().err


def test_make_data_with_a_student_keeps_the_experts_labels(tmp_path):
    rows = make_demo_data(tmp_path / "d", "--student", "--beta", "0.3", "--detour", "0", "--variants", "map")
    students = [r for r in rows if r["executed"] == "student"]
    assert students and len(students) < len(rows)
    for r in rows:
        parsed = parse_answer(r["target"], list(r["labels"]))
        assert parsed.ok and r["target"].startswith("Thought: ")  # the expert's voice, whoever acted
    assert any(r["executed_answer"] for r in students)  # the rule's own answers were acted on


def test_export_refuses_an_adapter_of_another_model(tmp_path, capsys):
    require("gguf", "safetensors", extra="train")
    import numpy as np
    from safetensors.numpy import save_file

    import tiny_gguf

    base = tiny_gguf.write_text_model(tmp_path / "tiny.gguf")
    folder = tmp_path / "adapter"
    folder.mkdir()
    (folder / "adapter_config.json").write_text(json.dumps({"peft_type": "LORA", "r": 2, "lora_alpha": 4}))
    save_file({"base_model.model.model.layers.0.self_attn.q_proj.lora_A.weight": np.zeros((2, 99), np.float32),
               "base_model.model.model.layers.0.self_attn.q_proj.lora_B.weight": np.zeros((64, 2), np.float32)},
              str(folder / "adapter_model.safetensors"))
    assert cli("export-lora", folder, "--base", base, "--output", tmp_path / "x.gguf") == 2
    assert "do not fit" in capsys.readouterr().err
    assert cli("export-lora", tmp_path, "--base", base, "--output", tmp_path / "x.gguf") == 2


def test_ship_navigator_writes_the_adapter_its_record_and_the_registry(tmp_path, monkeypatch):
    """eval/ship_navigator.py on a finished training: the shipped GGUF is export-lora's
    f16 of the adapter, training.json says how it was made (the commands, steps, time,
    losses, and the code: here a checkout with changes, whose patch ships beside the
    record) and both registry entries carry it; a registry without the entries stops
    it before the shipped folder is touched."""
    require("torch", "transformers", "peft", "gguf", extra="train")
    from mapgpt_local import provenance
    from mapgpt_local.identity import file_digest

    patch = "diff --git a/mapgpt_local/x.py b/mapgpt_local/x.py\n+changed = True\n"
    monkeypatch.setattr(provenance, "code_changes", lambda root=None: patch)

    import tiny_gguf

    base = tiny_gguf.write_text_model(tmp_path / "tiny.gguf")
    data, trained = tmp_path / "nav-data", tmp_path / "nav-run"
    make_demo_data(data, "--limit", "2", "--variants", "map", "--expert-thought", "short",
                   "--expert-plan", "current-and-next")
    # an explicit precision: `auto` depends on the CPU, and the record must name what ran
    assert cli("train", "--model", base, "--data", data, "--output", trained, "--steps", "2", "--batch", "2",
               "--checkpoint-every", "1", "--quiet", "--threads", "1", "--precision", "float32") == 0
    models = tmp_path / "models"
    models.mkdir()
    entries = [{"name": "nav", "backend": "llama-cpp"}, {"name": "nav-hf", "backend": "transformers"},
               {"name": "other", "backend": "llama-cpp"}]
    (models / "registry.json").write_text(json.dumps({"models": entries}))
    ship = [sys.executable, str(REPO / "eval" / "ship_navigator.py"), "--train", str(trained), "--name", "nav",
            "--models", str(models), "--base", str(base)]
    done = subprocess.run(ship, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    shipped = models / "nav"
    assert sorted(p.name for p in models.iterdir()) == ["nav", "registry.json"]
    record = json.loads((shipped / "training.json").read_text())
    assert cli("export-lora", trained / "adapter", "--base", base, "--dtype", "f16",
               "--output", tmp_path / "direct.gguf") == 0
    assert file_digest(shipped / "adapter.gguf") == record["adapter_gguf_sha256"] == file_digest(tmp_path / "direct.gguf")
    assert record["train_command"] == ("mapgpt-local train --data nav-data --output nav-run --steps 2 --batch 2 "
                                       "--lr 0.0002 --rank 8 --alpha 16 --variant map --seed 0 --precision float32")
    assert record["data_command"].startswith("mapgpt-local make-data --dataset ")
    assert record["data_command"].endswith("--variants map --holdout-scans 0 --expert-thought short "
                                           "--expert-plan current-and-next --output nav-data")
    assert record["data"][0]["make_data_settings"]["expert_thought"] == "short"
    assert record["data"][0]["make_data_settings"]["expert_plan"] == "current-and-next"
    history = json.loads((trained / "checkpoint" / "history.json").read_text())
    assert (record["steps"], record["samples"]) == (2, 4)
    assert record["last_loss"] == history["steps"][-1]["loss"] and record["first_loss"] == history["steps"][0]["loss"]
    assert record["train_seconds"] == round(sum(h["seconds"] for h in history["steps"]), 1)
    assert record["data"][0]["rows"] == json.loads((data / "summary.json").read_text())["rows"]
    assert record["trained_by"] == history["code"] and record["trained_by"][0]["dirty"] is True
    assert (shipped / record["trained_by"][0]["diff"]).read_text() == patch
    assert (trained / "adapter" / record["trained_by"][0]["diff"]).read_text() == patch
    assert "commit" in record["shipped_by"]
    registry = json.loads((models / "registry.json").read_text())["models"]
    assert [e["training"]["train_command"] for e in registry[:2]] == [record["train_command"]] * 2
    assert "training" not in registry[2]

    (models / "registry.json").write_text(json.dumps({"models": entries[2:]}))
    before = (shipped / "adapter.gguf").read_bytes()
    done = subprocess.run([*ship, "--step", "1"], capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and "needs entries nav and nav-hf" in done.stderr
    assert (shipped / "adapter.gguf").read_bytes() == before and json.loads((shipped / "training.json").read_text()) == record


@pytest.mark.llama
@pytest.mark.hf
def test_the_shipped_navigator_scores_alike_in_both_backends(tmp_path):
    """The registry's navigator in llama.cpp and in transformers (peft, the same LoRA
    GGUF): on demo prompts, the log-probabilities each gives the answer llama.cpp
    generates differ far less between the backends than the adapter moves them (the
    backends differ by llama.cpp's Q4_K_M kernels against the dequantised weights in
    torch, enough to flip a near-tie, so greedy texts are not compared)."""
    require("llama_cpp", extra="llama")
    torch = require("torch", "transformers", "peft", "gguf", extra="train")
    import numpy as np

    from mapgpt_local.llm import hf, llama_cpp
    from mapgpt_local.llm.base import CompletionRequest
    from mapgpt_local.llm.registry import ModelRegistry

    rows = make_demo_data(tmp_path / "d", "--variants", "map", "--detour", "0", "--limit", "12")
    chosen = [r for r in rows if r["step"] == 1][:3]
    registry = ModelRegistry.load()
    nav = llama_cpp.load(registry.resolve("gemma3-270m-nav", "llama-cpp"))
    base = llama_cpp.load(registry.resolve("gemma3-270m", "llama-cpp"))
    torch_nav = hf.load(registry.resolve("gemma3-270m-nav-hf", "transformers"))

    def llama_logprobs(backend, prompt, answer):
        seq = backend.sequence
        seq.keep(0)
        seq.evaluate(prompt)
        out = []
        for token in answer:
            logits = seq.logits().astype(np.float64)
            out.append(logits[token] - np.logaddexp.reduce(logits))
            seq.step(token)
        return np.array(out)

    def torch_logprobs(prompt, answer):
        with torch.no_grad():
            logits = torch_nav.engine.model_obj(input_ids=torch.tensor([prompt + answer])).logits[0].double()
        lp = torch.log_softmax(logits, -1)[len(prompt) - 1: -1]
        return lp[torch.arange(len(answer)), torch.tensor(answer)].numpy()

    for row in chosen:
        request = CompletionRequest(row["messages"][0]["content"], row["messages"][1]["content"],
                                    AnswerConstraint(labels=tuple(row["labels"]), thought_chars=1000,
                                                     planning_chars=600), max_tokens=1000)
        text = nav.complete(request).text
        assert parse_answer(text, list(row["labels"])).ok
        engine = nav.engine
        prompt = engine.tokenize(engine.chat_prompt(request.system, request.user))
        answer = torch_nav.engine.tokenizer(text, add_special_tokens=False)["input_ids"]
        with_adapter = llama_logprobs(nav, prompt, answer)
        across = np.abs(with_adapter - torch_logprobs(prompt, answer)).mean()
        adapter_effect = np.abs(with_adapter - llama_logprobs(base, prompt, answer)).mean()
        assert adapter_effect > 0.5 and across < 0.1 * adapter_effect, (across, adapter_effect)
