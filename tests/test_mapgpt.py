import ast
import math

import pytest

from mapgpt_local.data import load_episodes
from mapgpt_local.decoding import AnswerConstraint
from mapgpt_local.mapgpt import (MapGPTConfig, PromptSettings, TopologicalMap, build_action_options, direction_concept,
                                 parse_answer)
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
    assert render_supplementary(m, True) == "\nPlace 2, which is corresponding to Image 2"  # the reference's comma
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


def test_the_answer_constraint_carries_every_bound_of_the_config():
    config = MapGPTConfig(prompt=PromptSettings(use_planning=False, response_format="json"), thought_chars=11,
                          planning_chars=12, distance_chars=13)
    assert config.answer_constraint("AC") == AnswerConstraint(
        labels=("A", "C"), planning=False, response_format="json", thought_chars=11, distance_chars=13,
        planning_chars=12)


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


def test_unparseable_answers_fall_back_as_the_reference(demo):
    # before --stop-after (3) an unparseable answer takes the first movement option, then it stops
    result, record = run_demo(demo, "1_0", ["I think we should go left"] * 4)
    steps = record["steps"]
    assert record["parse_failures"] == 4 and record["fallbacks"] == 4
    assert [s["action"]["kind"] for s in steps] == ["move", "move", "move", "stop"]
    assert all(s["action"]["label"] == s["options"][0]["label"] == "A" for s in steps[:3])
    assert [s["fallback"].split(" (")[0] for s in steps] == ["first movement option"] * 3 + ["stop"]
    assert steps[0]["parse_error"] == "no 'Action:' field"
    assert len(result.trajectory) == 4


def test_step_record_has_pose_and_every_option(demo):
    import json

    from mapgpt_local.mapgpt.record import StepRecord

    result, record = run_demo(demo, "1_0", [answer("A"), answer("B"), answer("B"), answer("A")])
    steps = record["steps"]
    for step, (vp, heading, elevation) in zip(steps, result.trajectory):
        assert (step["viewpoint"], step["heading"], step["elevation"]) == (vp, heading, elevation)
        assert {tuple(o) for o in step["options"]} == {("label", "kind", "text", "viewpoint", "view_index", "place")}
        moves = [o for o in step["options"] if o["kind"] == "move"]
        assert moves and all(isinstance(o["view_index"], int) and o["place"] is not None for o in moves)
        assert step["prompt"].endswith(" " + str([f"{o['label']}. {o['text']}" for o in step["options"]]))
    # a move faces the chosen neighbour's view: the next step's heading is that view's
    chosen = next(o for o in steps[0]["options"] if o["label"] == "A")
    assert steps[1]["heading"] == pytest.approx((chosen["view_index"] % 12) * math.pi / 6)
    again = StepRecord.from_json(json.loads(json.dumps(steps[1])))
    assert again.to_json() == steps[1]
    with pytest.raises(KeyError, match="raw"):
        StepRecord.from_json({k: v for k, v in steps[1].items() if k != "raw"})


def test_no_map_and_no_planning_ablations(demo):
    _, record = run_demo(demo, "1_0", [answer("A")] * 2 + [answer("A")] * 2, use_map=False, use_planning=False)
    prompt, system = record["steps"][1]["prompt"], record["system"]
    assert "Map:" not in prompt and "Trajectory:" not in prompt and "Supplementary" not in prompt
    assert "Previous Planning" not in prompt and "'Map'" not in system and "New Planning" not in system
    assert "three parts" in system and "marked with IDs" not in system
    # the paper's baseline options and history: "{direction} {observation}", no place ids
    assert "Place" not in prompt
    options = ast.literal_eval(prompt.split("Action options (step 1): ")[1])
    assert options and all(line[1:3] == ". " and line.split(" to ", 1)[1].startswith("<") for line in options)
    assert record["steps"][1]["prompt"].split("History: ")[1].startswith("step 0: ")


def test_no_map_one_stage_numbers_the_option_images(demo):
    _, record = run_demo(demo, "1_0", [answer("A")] * 4, use_map=False, one_stage=True)
    step = record["steps"][1]
    moves = [o for o in step["options"] if o["kind"] == "move"]
    assert [o["text"].rsplit(" ", 2)[1:] for o in moves] == [["Image", str(i)] for i in range(len(moves))]
    assert len(step["images"]) == len(moves) and "Place" not in step["prompt"]


def test_coordinate_map_ablation(demo):
    _, record = run_demo(demo, "1_0", [answer("A"), answer("B"), answer("B"), answer("A")], map_format="coordinates")
    prompt = record["steps"][1]["prompt"]
    assert "is connected with" not in prompt
    assert "Place 0 is at (0.0, 0.0, 0.0)\nPlace 1 is at (0.0, 2.5, 0.0)" in prompt


def test_global_action_is_one_decision_along_the_known_route(demo):
    # 1_0 starts at the hall door: A forward, B right (kitchen door), then
    # place 4 (living room doorway) is a ghost; choose it globally.
    result, record = run_demo(demo, "1_0", [answer("A"), answer("B"), "Thought: back\nAction: E", answer("A")],
                              global_actions=True)
    third = record["steps"][2]
    assert third["action"]["kind"] == "global" and third["action"]["viewpoint"] == "dh_living_east"
    assert third["route"] == ["dh_hall_inner", "dh_living_east"]
    path = [t[0] for t in result.trajectory]
    assert path[:5] == ["dh_hall_door", "dh_hall_inner", "dh_kitchen_door", "dh_hall_inner", "dh_living_east"]
    # one decision, one of the episode's actions; the route's hops are in the trajectory and in TL
    assert [s["step"] for s in record["steps"]] == [0, 1, 2, 3]
    assert len(record["steps"]) == 4 and result.scores["steps"] == 4
    fourth = record["steps"][3]["prompt"]
    assert "Trajectory: Place 0 1 3 1 4" in fourth and "Action options (step 3):" in fourth
    assert "step 2: move back to Place 4" in fourth and "step 3:" not in fourth


def test_global_actions_count_as_one_action_against_the_limit(demo):
    from mapgpt_local.runner import run_episode
    from mapgpt_local.sim import NavEnv
    from tests.helpers import demo_agent

    ep = next(e for e in load_episodes(demo, "demo", "demo") if e.id == "1_0")
    agent = demo_agent(demo, [answer("A"), answer("B"), "Thought: back\nAction: E"], global_actions=True)
    result = run_episode(NavEnv(demo.graphs, max_actions=3), agent, ep)
    assert len(agent.episode_record().to_json()["steps"]) == 3  # truncated after the third decision, not its first hop
    assert [t[0] for t in result.trajectory][-1] == "dh_living_east"


def test_reverie_prompt_has_surroundings(demo):
    _, record = run_demo(demo, "11_115_0", [answer("A"), answer("A"), answer("A"), answer("A")])
    assert "Surroundings: " in record["steps"][0]["prompt"]
    assert "target object" in record["system"]


def test_shrink_policy_order():
    from mapgpt_local.mapgpt.agent import PromptDraft

    m = TopologicalMap()
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)]), views("b", "c"))
    m.update(obs("b", [("a", 3.1, 18)], 1), views("a"))
    values = {"history": "h", "supplementary": "\nPlace 2: <c>", "previous_planning": "p" * 200}
    steps = list(shrink_steps(PromptDraft(values, (), ()), ["one", "two", "three"], m))
    assert [w for w, _, _ in steps] == [
        ["history: dropped 1 oldest"], ["history: dropped 2 oldest"],
        ["history: dropped 2 oldest", "supplementary: ids only"],
        ["history: dropped 2 oldest", "supplementary: ids only", "previous planning: cut"]]
    assert steps[0][1]["history"] == "(steps 0-0 omitted), step 1: two, step 2: three"
    assert steps[2][1]["supplementary"] == "\nPlaces 2"
    assert len(steps[3][1]["previous_planning"]) == 80
    assert all(images == () for _, _, images in steps) and "images" not in steps[3][1]


def test_one_stage_attaches_every_observed_place_and_drops_oldest_visited_first():
    from mapgpt_local.mapgpt.agent import PromptDraft, cap_images
    from mapgpt_local.mapgpt.render import image_drop_order, prompt_images

    m = TopologicalMap()
    pics = lambda *vps: {v: ViewDescription(f"<{v}>", image=f"{v}.jpg") for v in vps}
    m.update(obs("a", [("b", 0, 12), ("c", 1.5, 15)]), pics("b", "c"))
    m.update(obs("b", [("a", 3.1, 18), ("d", 0, 12)], 1), pics("a", "d"))
    m.update(obs("d", [("b", 3.1, 18), ("e", 0, 12)], 2), pics("b", "e"))
    options = build_action_options(m, obs("d", [("b", 3.1, 18), ("e", 0, 12)], 2), one_stage=True, stop_allowed=False)
    # visited places (a was seen again from b), the current place, options and ghosts, in place order
    images = prompt_images(m, options)
    assert [label for label, _ in images] == ["Image 0", "Image 1", "Image 2", "Image 3", "Image 4"]
    # first to go: visited a, then the current place d, then ghost c; the options' b and e stay
    assert image_drop_order(m, options) == ["Image 0", "Image 3", "Image 2"]
    values = {"images": "", "history": "h", "supplementary": "s", "previous_planning": "p"}
    draft = PromptDraft(values, tuple(images), tuple(image_drop_order(m, options)))
    capped = cap_images(draft, 3)
    assert capped.left_out == ("Image 0", "Image 3") and capped.values["images"] == "Image 1, Image 2, Image 4"
    assert cap_images(draft, 1).images == (("Image 1", "b.jpg"), ("Image 4", "e.jpg"))  # options are kept
    steps = list(shrink_steps(draft, ["one"], m))
    assert [w for w, _, _ in steps[:3]] == [["images: left out Image 0"], ["images: left out Image 0, Image 3"],
                                            ["images: left out Image 0, Image 3, Image 2"]]
    assert steps[2][2] == (("Image 1", "b.jpg"), ("Image 4", "e.jpg"))


def test_max_images_caps_or_stops(demo):
    _, record = run_demo(demo, "1_0", [answer(l) for l in "ABCA"], one_stage=True, max_images=2)
    steps = record["steps"]
    assert all(len(s["images"]) <= max(2, sum(o["kind"] == "move" for o in s["options"])) for s in steps)
    capped = [s for s in steps if s["shrunk"]]
    assert capped and all(s["shrunk"][0].startswith("images: left out") and "(--max-images 2)" in s["shrunk"][0]
                          for s in capped)
    _, record = run_demo(demo, "1_0", [answer(l) for l in "ABCA"], one_stage=True, max_images=2,
                         over_max_images="stop")
    last = record["steps"][-1]
    assert last["action"]["kind"] == "stop" and last["fallback"].startswith("stop (") and last["raw"] == ""
    assert record["llm_calls"] == len(record["steps"]) - 1


def test_image_tokens_count_against_the_context(demo):
    """A one-stage step whose images overflow the budget leaves out images, oldest visited first."""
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
    # room for the words of a step and four images, not more
    agent.backend = CostlyImages([answer(l) for l in "ABCA"], context_size=system_words + 1704 + 200 + 4 * 150)
    run_episode(NavEnv(demo.graphs), agent, ep)
    steps = agent.episode_record().to_json()["steps"]
    assert steps[0]["shrunk"] == []
    squeezed = [s for s in steps if s["shrunk"]]
    assert squeezed and all(len(s["shrunk"]) == 1 and s["shrunk"][0].startswith("images: left out Image ")
                            for s in squeezed)
    for s in squeezed:
        attached = s["prompt"].splitlines()[0].split(": ", 1)[1].split(", ")
        assert len(attached) == len(s["images"]) <= 4
        left_out = s["shrunk"][0].removeprefix("images: left out ").split(", ")
        assert not set(left_out) & set(attached)
        offered = {f"Image {o['place']}" for o in s["options"] if o["place"] is not None}
        assert offered <= set(attached)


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
    # words stand for tokens here: the system message, the answer reserve (the field bounds,
    # 1000 + 40 + 600, plus 64), then step messages of 98, 134, 190 and
    # 246 words: a 200-word budget fits the first three
    system_words = agent.backend.count_tokens(render_system_for(agent, ep))
    agent.backend = ScriptedBackend([answer(l) for l in "AAAAAA"], context_size=system_words + 1704 + 200)
    run_episode(NavEnv(demo.graphs), agent, ep)
    steps = agent.episode_record().to_json()["steps"]
    assert [s["shrunk"] for s in steps[:3]] == [[], [], []]
    # the fourth step does not fit even with one history entry left, so Supplementary Info went too
    assert steps[3]["shrunk"] == ["history: dropped 2 oldest", "supplementary: ids only"]
    assert "(steps 0-1 omitted), step 2:" in steps[3]["prompt"] and "\nPlaces " in steps[3]["prompt"]
    assert len(steps[3]["prompt"].split()) <= 200


def test_template_lines_by_tag_and_continuation():
    from mapgpt_local.errors import MapGPTError
    from mapgpt_local.templating import fill

    template = "@a One.\n@b + Two.\n@!b +, three.\nFour ${x}."
    assert fill(template, {"a", "b"}, {"x": "4"}) == "One. Two.\nFour 4."
    assert fill(template, {"a"}, {"x": "4"}) == "One., three.\nFour 4."
    with pytest.raises(MapGPTError, match="continues no line"):
        fill("@a + orphan", {"a"}, {}, "t.txt")


def test_options_layouts():
    from mapgpt_local.mapgpt.render import ActionOption, render_action_options

    options = [ActionOption("A", "stop", "stop"), ActionOption("B", "move", "turn left to Place 1: <a man's chair>")]
    assert render_action_options(options) == " ['A. stop', \"B. turn left to Place 1: <a man's chair>\"]"
    assert render_action_options(options, "lines") == "\nA. stop\nB. turn left to Place 1: <a man's chair>"
    with pytest.raises(ValueError, match="unknown options layout"):
        render_action_options(options, "table")
