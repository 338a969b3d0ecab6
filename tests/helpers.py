"""Running the MapGPT agent on demo episodes with scripted answers, for tests."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

from mapgpt_local.data import load_episodes
from mapgpt_local.llm.simple import ScriptedBackend
from mapgpt_local.mapgpt import MapGPTAgent, MapGPTConfig, PromptSettings, PromptTemplates
from mapgpt_local.observe import Observer
from mapgpt_local.runner import run_episode
from mapgpt_local.sim import NavEnv


def answer(letter: str, plan: str = "Go on toward the goal.") -> str:
    return f"Thought: I choose {letter}.\nDistance: unknown\nNew Planning: {plan}\nAction: {letter}"


CONFIG_KEYS = {f.name for f in fields(MapGPTConfig)} - {"prompt"}


def demo_agent(data, answers, *, one_stage=False, observer=None, **settings) -> MapGPTAgent:
    """``settings`` are PromptSettings fields, or MapGPTConfig fields."""
    observer = observer or Observer.from_data(data, image_root=data.root / "images" if one_stage else None)
    config_kw = {k: settings.pop(k) for k in list(settings) if k in CONFIG_KEYS}
    config = MapGPTConfig(prompt=PromptSettings(one_stage=one_stage, **settings), **config_kw)
    return MapGPTAgent(ScriptedBackend(list(answers)), observer, PromptTemplates.load(), config)


def run_demo(data, episode_id, answers, **kw):
    ep = next(e for e in load_episodes(data, "demo", "demo") if e.id == episode_id)
    agent = demo_agent(data, answers, **kw)
    result = run_episode(NavEnv(data.graphs), agent, ep)
    return result, agent.episode_record().to_json()


class RecordingBackend:
    """Wraps a backend and keeps every request it served."""

    def __init__(self, inner):
        self.inner, self.requests = inner, []
        self.name, self.model, self.context_size = inner.name, inner.model, inner.context_size

    @property
    def capabilities(self):
        return self.inner.capabilities

    def count_tokens(self, text):
        return self.inner.count_tokens(text)

    def count_image_tokens(self, images):
        return self.inner.count_image_tokens(images)

    def prompt_tokens(self, system, user, images=()):
        return self.inner.prompt_tokens(system, user, images)

    def complete(self, request):
        self.requests.append(request)
        return self.inner.complete(request)


def recorded_requests(data, episodes, response_formats=("text",), **prompt) -> list:
    """Every step request of ``episodes``, in order, gathered by driving the agent
    with the rule backend (episode i answers in ``response_formats[i % len]``)."""
    from mapgpt_local.llm.simple import RuleBackend

    recorder = RecordingBackend(RuleBackend())
    env = NavEnv(data.graphs)
    for i, ep in enumerate(episodes):
        agent = demo_agent(data, [], response_format=response_formats[i % len(response_formats)], **prompt)
        agent.backend = recorder
        run_episode(env, agent, ep)
    return recorder.requests


def varied_requests(data, n: int, response_formats=("text",), one_stage=False, **prompt):
    """``n`` real step requests from the demo episodes (both tasks, many option sets)."""
    requests = recorded_requests(data, load_episodes(data, "demo", "demo"), response_formats,
                                 one_stage=one_stage, **prompt)
    step = max(1, len(requests) // n)
    chosen = requests[::step][:n]
    assert len(chosen) == n, f"only {len(requests)} requests gathered"
    return chosen


def episode_requests(data, episode_id: str, **prompt):
    """Every step request of one demo episode, in order."""
    episode = next(e for e in load_episodes(data, "demo", "demo") if e.id == episode_id)
    return recorded_requests(data, [episode], **prompt)


def fake_navgpt(root: Path, data, scan: str) -> Path:
    """A NavGPT-shaped release for one scan whose texts say which direction and
    elevation they describe."""
    viewpoints = data.graphs[scan].viewpoints
    captions = {vp: [f"down: {vp} floor at {45 * i}\nmiddle: {vp} at {45 * i} degrees\ntop: {vp} ceiling at {45 * i}"
                     for i in range(8)] for vp in viewpoints}
    summaries = {vp: [f"All of {vp} toward {45 * i}." for i in range(8)] for vp in viewpoints}
    objects = {vp: [{"lamp ": {"heading": 45.0 * i, "distance": 1.0}, f"chair_{i}": {"heading": 45.0 * i, "distance": 2.5},
                     "chair": {"heading": 45.0 * i, "distance": 1.5}} for i in range(8)] for vp in viewpoints}
    for folder, content in (("observations_list", captions), ("observations_list_summarized", summaries),
                            ("objects_list", objects)):
        (root / folder).mkdir(parents=True, exist_ok=True)
        (root / folder / f"{scan}.json").write_text(json.dumps(content))
    return root
