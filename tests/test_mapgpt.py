import math

import pytest

from mapgpt_local.data import load_episodes
from mapgpt_local.mapgpt import TopologicalMap, build_action_options, direction_concept, parse_answer
from mapgpt_local.mapgpt.agent import shrink_steps
from mapgpt_local.mapgpt.render import (
    carry_planning,
    render_history,
    render_map,
    render_supplementary,
    render_trajectory,
)
from mapgpt_local.observe import ViewDescription, count_objects
from mapgpt_local.sim import AgentState, Neighbour, Observation
from tests.helpers import answer, run_demo


def obs(vp, neighbours, step=0, heading=0.0):
    ns = tuple(Neighbour(n, 0.0, 0.0, 1.0, h, 0.0, ix) for n, h, ix in neighbours)
    return Observation(AgentState("s", vp, heading), ns, step)


def views(*vps):
    return {v: ViewDescription(f"<{v}>") for v in vps}


@pytest.mark.parametrize("rel_heading, rel_elevation, concept", [
    (0.0, 0.5, "go up to"), (1.0, -0.5, "go down to"), (0.0, 0.0, "go forward to"),
    (-0.3, 0, "turn left to"), (-math.pi / 2, 0, "turn left to"), (-2.0, 0, "turn around to"),
    (-5.0, 0, "turn right to"), (0.3, 0, "turn right to"), (math.pi / 2, 0, "turn right to"),
    (2.5, 0, "turn around to"), (5.0, 0, "turn left to"),
])
def test_six_direction_concepts(rel_heading, rel_elevation, concept):
    assert direction_concept(rel_heading, rel_elevation) == concept


def test_place_ids_follow_first_observation_and_never_change():
    m = TopologicalMap()
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)]), views("b", "c"))
    assert m.place_of == {"a": 0, "b": 1, "c": 2}
    m.update(obs("b", [("a", 3.1, 18), ("d", 0, 12)], 1), views("a", "d"))
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)], 2), views("b", "c"))  # revisit
    assert m.place_of == {"a": 0, "b": 1, "c": 2, "d": 3}
    assert m.trajectory == [0, 1, 0]
    assert render_trajectory(m) == "Place 0 1 0"
    # one map line per distinct explored place; the revisit adds none
    assert render_map(m) == "\nPlace 0 is connected with Places 1, 2\nPlace 1 is connected with Places 0, 3"


def test_ghost_places_are_observed_unvisited_and_not_accessible():
    m = TopologicalMap()
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)]), views("b", "c"))
    assert m.ghost_places() == [] and render_supplementary(m, False) == "Nothing yet."
    m.update(obs("b", [("a", 3.1, 18), ("d", 0, 12)], 1), views("a", "d"))
    assert m.ghost_places() == [2]
    assert render_supplementary(m, False) == "\nPlace 2: <c>"
    assert render_supplementary(m, True) == "\nPlace 2 which is corresponding to Image 2"
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)], 2), views("b", "c"))  # back: c accessible, d a ghost
    assert m.ghost_places() == [3]
    assert m.route_to(3) == [0, 1, 3]


def test_option_letters_map_to_neighbours_in_order():
    m = TopologicalMap()
    o = obs("a", [("b", 0.0, 12), ("c", math.pi / 2, 15), ("d", math.pi, 18)], step=3)
    m.update(o, views("b", "c", "d"))
    options = build_action_options(m, o, one_stage=False, stop_allowed=True)
    assert [(x.label, x.kind, x.viewpoint) for x in options] == [
        ("A", "stop", None), ("B", "move", "b"), ("C", "move", "c"), ("D", "move", "d")]
    assert options[1].render() == "B. go forward to Place 1: <b>"
    assert options[2].text == "turn right to Place 2: <c>"
    assert options[3].text.startswith("turn around to")
    no_stop = build_action_options(m, o, one_stage=True, stop_allowed=False)
    assert [x.label for x in no_stop] == ["A", "B", "C"] and no_stop[0].viewpoint == "b"
    assert no_stop[0].text == "go forward to Place 1 which is corresponding to Image 1"


def test_global_actions_add_ghost_places():
    m = TopologicalMap()
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)]), views("b", "c"))
    o = obs("b", [("a", math.pi, 18)], 1)
    m.update(o, views("a"))
    options = build_action_options(m, o, one_stage=False, stop_allowed=False, global_actions=True)
    assert [(x.kind, x.place) for x in options] == [("move", 0), ("global", 2)]
    assert options[1].text == "move back to Place 2: <c>"


def test_history_and_planning_text():
    assert render_history([]) == "The navigation has just begun, with no history."
    assert render_history(["go up to Place 1", "stop"]) == "step 0: go up to Place 1, step 1: stop"
    assert render_history(["x", "y", "z"], omit_oldest=2) == "(steps 0-1 omitted), step 2: z"
    assert carry_planning("New plan: go to the new room") == "Previous plan: go to the previous room"


def test_count_objects_merges_and_counts():
    assert count_objects(["wall", "bed", "wall", "coffee#table"]) == "2 walls, bed, coffee table"
    assert count_objects(["glass", "glass", "shelf", "shelf", "shelf", "toy", "toy"]) == "3 shelfs, 2 glasses, 2 toys"
    assert count_objects([]) == ""


@pytest.mark.parametrize("text, letter", [
    ("Thought: go\nDistance: 2 m\nNew Planning: p\nAction: B", "B"),
    ("**Thought:** go\n**Distance:** far\n**New Planning:** p\n**Action:** **C**", "C"),
    ("thought: go\naction: c.", "C"),
    ("  Thought : x\n### Action: D. turn left to Place 3", "D"),
    ('{"Thought": "x", "New Planning": "p", "Action": "B"}', "B"),
    ('Sure! ```json\n{"thought": "x", "action": "A"}\n```', "A"),
])
def test_parser_accepts_real_model_formats(text, letter):
    a = parse_answer(text, ["A", "B", "C", "D"])
    assert a.ok and a.action == letter


def test_parser_fields_and_failures():
    a = parse_answer("Thought: t1\nDistance: 3 m\nNew Planning: step one\nAction: A", ["A", "B"])
    assert (a.thought, a.distance, a.planning) == ("t1", "3 m", "step one")
    assert parse_answer("Thought: I will go left", ["A"]).error == "no 'Action:' field"
    assert "not one of the options AB" in parse_answer("Action: E", ["A", "B"]).error
    assert parse_answer('{"Action": "Z"}', ["A"], "json").error.startswith("Action Z")


def test_scripted_episode_and_per_step_record(demo):
    result, record = run_demo(demo, "1_0", [answer("A"), answer("B"), answer("B"), answer("A")])
    assert [t[0] for t in result.trajectory] == ["dh_hall_door", "dh_hall_inner", "dh_kitchen_door", "dh_kitchen_counter"]
    assert result.scores["sr"] == 1.0
    steps = record["steps"]
    assert len(steps) == 4 and record["parse_failures"] == 0
    assert steps[-1]["action"] == {"label": "A", "kind": "stop", "text": "stop", "viewpoint": None}
    assert steps[1]["parsed"]["planning"] == "Go on toward the goal."
    assert "Previous Planning:\nGo on toward the goal." in steps[2]["prompt"]
    assert all(s["tokens_in"] > 0 and s["tokens_out"] > 0 for s in steps)


def test_unparseable_answer_stops_and_is_counted(demo):
    result, record = run_demo(demo, "1_0", ["I think we should go left"])
    assert record["parse_failures"] == 1 and len(result.trajectory) == 1
    assert record["steps"][0]["parse_error"] == "no 'Action:' field"


def test_no_map_and_no_planning_ablations(demo):
    _, record = run_demo(demo, "1_0", [answer("A")] * 2 + [answer("A")] * 2, use_map=False, use_planning=False)
    prompt, system = record["steps"][1]["prompt"], record["system"]
    assert "Map:" not in prompt and "Trajectory:" not in prompt and "Supplementary" not in prompt
    assert "Previous Planning" not in prompt and "'Map'" not in system and "New Planning" not in system
    assert "three parts" in system


def test_coordinate_map_ablation(demo):
    _, record = run_demo(demo, "1_0", [answer("A"), answer("B"), answer("B"), answer("A")], map_format="coordinates")
    prompt = record["steps"][1]["prompt"]
    assert "is connected with" not in prompt
    assert "Place 0 is at (0.0, 0.0, 0.0)\nPlace 1 is at (0.0, 2.5, 0.0)" in prompt


def test_global_action_walks_the_known_route(demo):
    # 1_0 starts at the hall door: A forward, B right (kitchen door), then
    # place 4 (living room doorway) is a ghost; choose it globally.
    result, record = run_demo(demo, "1_0", [answer("A"), answer("B"), "Thought: back\nAction: E", answer("A")],
                              global_actions=True)
    third = record["steps"][2]
    assert third["action"]["kind"] == "global" and third["action"]["viewpoint"] == "dh_living_east"
    path = [t[0] for t in result.trajectory]
    assert path[:5] == ["dh_hall_door", "dh_hall_inner", "dh_kitchen_door", "dh_hall_inner", "dh_living_east"]
    assert len(record["steps"]) == 4  # the route's intermediate move needed no decision


def test_reverie_prompt_has_surroundings(demo):
    _, record = run_demo(demo, "11_115_0", [answer("A"), answer("A"), answer("A"), answer("A")])
    assert "Surroundings: " in record["steps"][0]["prompt"]
    assert "target object" in record["system"]


def test_shrink_policy_order(demo):
    m = TopologicalMap()
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)]), views("b", "c"))
    m.update(obs("b", [("a", 3.1, 18)], 1), views("a"))
    values = {"history": "h", "supplementary": "\nPlace 2: <c>", "previous_planning": "p" * 200}
    steps = list(shrink_steps(values, ["one", "two", "three"], m, (), ()))
    assert [w for w, _, _ in steps] == ["history: dropped 1 oldest", "history: dropped 2 oldest",
                                        "supplementary: ids only", "previous planning: cut"]
    assert steps[0][1]["history"] == "(steps 0-0 omitted), step 1: two, step 2: three"
    assert steps[2][1]["supplementary"] == "\nPlaces 2"
    assert len(steps[3][1]["previous_planning"]) == 80
    assert all(images == () for _, _, images in steps) and "images" not in steps[3][1]


def test_shrinking_supplementary_info_stops_attaching_its_images():
    m = TopologicalMap()
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)]), views("b", "c"))
    m.update(obs("b", [("a", 3.1, 18)], 1), views("a"))
    everything = (("Image 0", "a.jpg"), ("Image 2", "c.jpg"))
    options_only = (("Image 0", "a.jpg"),)
    values = {"history": "h", "supplementary": "\nPlace 2 which is corresponding to Image 2",
              "previous_planning": "p", "images": "Image 0, Image 2"}
    steps = list(shrink_steps(values, ["one"], m, everything, options_only))
    assert [(w, images) for w, _, images in steps] == [("supplementary: ids only", options_only),
                                                       ("previous planning: cut", options_only)]
    assert steps[0][1]["images"] == "Image 0" and steps[0][1]["supplementary"] == "\nPlaces 2"


def test_image_tokens_count_against_the_context(demo):
    """A one-stage step whose images alone overflow the budget drops the ghost images."""
    from mapgpt_local.llm.simple import ScriptedBackend
    from mapgpt_local.runner import run_episode
    from mapgpt_local.sim import NavEnv
    from tests.helpers import demo_agent

    class CostlyImages(ScriptedBackend):
        def count_image_tokens(self, images):
            return 150 * len(images)

    ep = next(e for e in load_episodes(demo, "demo", "demo") if e.id == "1_0")
    agent = demo_agent(demo, [], one_stage=True)
    system_words = agent.backend.count_tokens(render_system_for(agent, ep))
    # room for the words of a step and four images, not five or six
    agent.backend = CostlyImages([answer(l) for l in "ABCA"], context_size=system_words + 736 + 200 + 4 * 150)
    run_episode(NavEnv(demo.graphs), agent, ep)
    steps = agent.episode_record()["steps"]
    assert steps[0]["shrunk"] == [] and len(steps[0]["images"]) == 1
    squeezed = [s for s in steps if s["shrunk"]]
    assert squeezed and all(s["shrunk"] == ["supplementary: ids only"] for s in squeezed)
    for s in squeezed:
        attached = s["prompt"].splitlines()[0].split(": ", 1)[1].split(", ")
        assert len(attached) == len(s["images"]) <= 4
        assert "corresponding to Image" not in s["prompt"].split("Supplementary Info:")[1].split("Action options")[0]


def render_system_for(agent, episode) -> str:
    from mapgpt_local.mapgpt.prompt import render_system

    return render_system(agent.templates, episode.task, agent.config.prompt)


def test_long_prompt_is_shrunk_and_recorded(demo):
    from mapgpt_local.llm.simple import ScriptedBackend
    from mapgpt_local.runner import run_episode
    from mapgpt_local.sim import NavEnv
    from tests.helpers import demo_agent

    ep = next(e for e in load_episodes(demo, "demo", "demo") if e.id == "2_0")
    agent = demo_agent(demo, [])
    # words stand for tokens here: system 414, answer reserve 300+300+40+64 plus a 32 margin,
    # step messages 98, 134, 190, 246 words: a 200-word budget fits the first three
    agent.backend = ScriptedBackend([answer(l) for l in "AAAAAA"], context_size=414 + 736 + 200)
    run_episode(NavEnv(demo.graphs), agent, ep)
    steps = agent.episode_record()["steps"]
    assert [s["shrunk"] for s in steps[:3]] == [[], [], []]
    # the fourth step does not fit even with one history entry left, so Supplementary Info went too
    assert steps[3]["shrunk"] == ["supplementary: ids only"]
    assert "(steps 0-1 omitted), step 2:" in steps[3]["prompt"] and "\nPlaces " in steps[3]["prompt"]
    assert len(steps[3]["prompt"].split()) <= 200
