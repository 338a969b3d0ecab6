"""Running the MapGPT agent on demo episodes with scripted answers, for tests."""

from __future__ import annotations

from mapgpt_local.data import load_episodes
from mapgpt_local.llm.simple import ScriptedBackend
from mapgpt_local.mapgpt import MapGPTAgent, MapGPTConfig, PromptSettings, PromptTemplates
from mapgpt_local.observe import CaptionStore, ImageStore, ObjectIndex, Observer
from mapgpt_local.runner import run_episode
from mapgpt_local.sim import NavEnv


def answer(letter: str, plan: str = "Go on toward the goal.") -> str:
    return f"Thought: I choose {letter}.\nDistance: unknown\nNew Planning: {plan}\nAction: {letter}"


def demo_agent(data, answers, *, one_stage=False, **prompt) -> MapGPTAgent:
    observer = Observer(ObjectIndex(data.bboxes), CaptionStore.from_file(data.root / "captions.json"),
                        ImageStore(data.root / "images") if one_stage else None)
    config = MapGPTConfig(prompt=PromptSettings(one_stage=one_stage, **prompt))
    return MapGPTAgent(ScriptedBackend(list(answers)), observer, PromptTemplates.load(), config)


def run_demo(data, episode_id, answers, **kw):
    ep = next(e for e in load_episodes(data, "demo", "demo") if e.id == episode_id)
    agent = demo_agent(data, answers, **kw)
    result = run_episode(NavEnv(data.graphs), agent, ep)
    return result, agent.episode_record()
