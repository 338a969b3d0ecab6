"""The MapGPT agent: map, prompt, backend call, parse, act."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..data.episodes import Episode
from ..decoding.constraint import AnswerConstraint
from ..llm.base import Backend, CompletionRequest
from ..observe.views import Observer
from ..sim.env import Action, Observation, Stop
from ..sim.graph import NavGraph
from .parse import parse_answer
from .prompt import PromptSettings, render_system, render_user, step_values
from .render import (
    INITIAL_PLANNING,
    ActionOption,
    build_action_options,
    carry_planning,
    prompt_images,
    render_history,
    render_image_list,
)
from .templates import PromptTemplates
from .topo_map import TopologicalMap


LAYOUT_MARGIN = 32  # tokens the chat template or completion layout adds around the messages


@dataclass(frozen=True)
class MapGPTConfig:
    prompt: PromptSettings = field(default_factory=PromptSettings)
    stop_after: int = 3
    constrained: bool = True
    max_tokens: int = 256
    temperature: float = 0.0
    seed: int = 0
    thought_chars: int = 300
    planning_chars: int = 300
    distance_chars: int = 40


@dataclass
class EpisodeState:
    episode: Episode
    tmap: TopologicalMap = field(default_factory=TopologicalMap)
    history: list[str] = field(default_factory=list)
    planning: str = INITIAL_PLANNING
    route: list[str] = field(default_factory=list)
    steps: list[dict] = field(default_factory=list)
    system: str = ""
    system_tokens: int = 0


def shrink_steps(values: dict[str, str], history: list[str], tmap: TopologicalMap, images: tuple, option_images: tuple):
    """Ever smaller ``(what, values, images)``, for prompts longer than the context.

    Policy: drop the oldest history entries first (keeping the last), then reduce
    Supplementary Info to bare place ids (one-stage: and stop attaching the images
    only it referred to), then cut Previous Planning to 80 characters.
    """
    for k in range(1, len(history)):
        yield f"history: dropped {k} oldest", {**values, "history": render_history(history, omit_oldest=k)}, images
    slim = {**values, "history": render_history(history, omit_oldest=max(len(history) - 1, 0))}
    ghosts = tmap.ghost_places()
    if ghosts:
        slim["supplementary"] = "\nPlaces " + ", ".join(map(str, ghosts))
    if images:
        slim["images"] = render_image_list(option_images)
    yield "supplementary: ids only", slim, option_images
    yield "previous planning: cut", {**slim, "previous_planning": slim["previous_planning"][:80]}, option_images


@dataclass
class MapGPTAgent:
    backend: Backend
    observer: Observer
    templates: PromptTemplates
    config: MapGPTConfig = field(default_factory=MapGPTConfig)
    name: str = "mapgpt"
    state: EpisodeState | None = field(default=None, init=False)

    def reset(self, episode: Episode, graph: NavGraph) -> None:
        system = render_system(self.templates, episode.task, self.config.prompt)
        self.state = EpisodeState(episode, system=system, system_tokens=self.backend.count_tokens(system))

    def _constraint(self, options: list[ActionOption]) -> AnswerConstraint:
        c = self.config
        return AnswerConstraint(
            labels=tuple(o.label for o in options),
            planning=c.prompt.use_planning,
            response_format=c.prompt.response_format,
            thought_chars=c.thought_chars,
            distance_chars=c.distance_chars,
            planning_chars=c.planning_chars,
        )

    def _fit(self, values: dict[str, str], st: EpisodeState, constraint: AnswerConstraint | None,
             images: tuple, option_images: tuple) -> tuple[str, tuple, list[str]]:
        """The user message and its images, shrunk by policy when prompt plus answer
        would not fit the context."""
        settings, task = self.config.prompt, st.episode.task
        answer = constraint.token_budget(self.config.max_tokens) if constraint else self.config.max_tokens
        budget = self.backend.context_size - answer - LAYOUT_MARGIN - st.system_tokens

        def fits(user: str, attached: tuple) -> bool:
            return self.backend.count_tokens(user) + self.backend.count_image_tokens(attached) <= budget

        user = render_user(self.templates, task, settings, values)
        if fits(user, images):
            return user, images, []
        for what, smaller, attached in shrink_steps(values, st.history, st.tmap, images, option_images):
            user = render_user(self.templates, task, settings, smaller)
            if fits(user, attached):
                return user, attached, [what]
        return user, attached, ["still longer than the context after every shrink"]

    def act(self, observation: Observation) -> Action:
        st = self.state
        assert st is not None, "reset() first"
        scan, here = observation.state.scan, observation.state.viewpoint
        views = {n.viewpoint: self.observer.describe(scan, here, n.view_index) for n in observation.neighbours}
        st.tmap.update(observation, views)
        if st.route:  # walking a global action's route: no new decision
            return st.route.pop(0)

        settings = self.config.prompt
        options = build_action_options(
            st.tmap, observation,
            one_stage=settings.one_stage,
            stop_allowed=observation.step >= self.config.stop_after,
            global_actions=settings.global_actions,
        )
        surroundings = self.observer.surroundings(scan, here) if st.episode.task == "reverie" else ""
        images = option_images = ()
        if settings.one_stage:
            images = tuple(prompt_images(st.tmap, options))
            option_images = tuple(prompt_images(st.tmap, options, ghosts=False))
        values = step_values(st.episode, st.tmap, options, st.history, st.planning, surroundings, settings, images)
        constraint = self._constraint(options) if self.config.constrained else None
        user, images, shrunk = self._fit(values, st, constraint, images, option_images)
        request = CompletionRequest(
            system=st.system,
            user=user,
            constraint=constraint,
            images=images,
            max_tokens=self.config.max_tokens,
            temperature=self.config.temperature,
            seed=self.config.seed + len(st.steps),
            hints={
                "episode_id": st.episode.id,
                "instruction": st.episode.instruction,
                "options": [{"label": o.label, "kind": o.kind, "text": o.text, "place": o.place} for o in options],
                "visited_places": list(st.tmap.trajectory),
            },
        )
        completion = self.backend.complete(request)
        parsed = parse_answer(completion.text, [o.label for o in options], settings.response_format)
        chosen = next((o for o in options if o.label == parsed.action), None)
        if chosen is None:  # unparseable: stop, as the reference does
            chosen = ActionOption(label="-", kind="stop", text="stop")
        st.steps.append({
            "step": observation.step,
            "viewpoint": here,
            "prompt": user,
            "images": [str(p) for _, p in images],
            "raw": completion.text,
            "parsed": {"thought": parsed.thought, "distance": parsed.distance, "planning": parsed.planning, "action": parsed.action},
            "parse_error": parsed.error,
            "action": {"label": chosen.label, "kind": chosen.kind, "text": chosen.text, "viewpoint": chosen.viewpoint},
            "tokens_in": completion.tokens_in,
            "tokens_out": completion.tokens_out,
            "cached_tokens": completion.cached_tokens,
            "seconds": completion.seconds,
            "option_scores": completion.option_scores,
            "stop_reason": completion.stop_reason,
            "shrunk": shrunk,
        })
        st.history.append(chosen.text)
        if settings.use_planning and parsed.planning:
            st.planning = carry_planning(parsed.planning)
        if chosen.kind == "stop":
            return Stop
        if chosen.kind == "global":
            route = [st.tmap.viewpoints[p] for p in st.tmap.route_to(chosen.place)]
            st.route = route[2:]
            return route[1]
        return chosen.viewpoint

    def episode_record(self) -> dict:
        st = self.state
        assert st is not None
        steps = st.steps
        return {
            "llm_calls": len(steps),
            "parse_failures": sum(s["parse_error"] is not None for s in steps),
            "tokens_in": sum(s["tokens_in"] for s in steps),
            "tokens_out": sum(s["tokens_out"] for s in steps),
            "cached_tokens": sum(s["cached_tokens"] for s in steps),
            "seconds": sum(s["seconds"] for s in steps),
            "shrunk_steps": sum(bool(s["shrunk"]) for s in steps),
            "system": st.system,
            "steps": steps,
        }


def summarize_runs(rows: list[dict]) -> dict:
    """Run-level MapGPT figures from ``preds.jsonl`` rows (their ``agent`` part)."""
    agents = [r.get("agent") or {} for r in rows]
    calls = sum(a.get("llm_calls", 0) for a in agents)
    tokens_in = sum(a.get("tokens_in", 0) for a in agents)
    per = (lambda total: total / calls) if calls else (lambda total: 0.0)
    return {
        "llm_calls": calls,
        "parse_failures": sum(a.get("parse_failures", 0) for a in agents),
        "parse_failure_rate": per(sum(a.get("parse_failures", 0) for a in agents)),
        "shrunk_steps": sum(a.get("shrunk_steps", 0) for a in agents),
        "tokens_in_per_step": per(tokens_in),
        "tokens_out_per_step": per(sum(a.get("tokens_out", 0) for a in agents)),
        "seconds_per_step": per(sum(a.get("seconds", 0.0) for a in agents)),
        "cached_prompt_share": (sum(a.get("cached_tokens", 0) for a in agents) / tokens_in) if tokens_in else 0.0,
    }
