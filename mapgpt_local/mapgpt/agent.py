"""The MapGPT agent: map, prompt, backend call, parse, act.

``MapGPTAgent.act`` reads as the method's loop; each of its jobs (options, images,
fitting the context, the request, resolving the answer, the record, the state
update) is one function here or in ``render``/``prompt``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..data.episodes import Episode
from ..decoding.constraint import AnswerConstraint
from ..errors import EpisodeError
from ..llm.base import Backend, Completion, CompletionRequest, OfferedOption, StepView, stop_label
from ..observe.views import Observer
from ..sim.env import Action, Observation, Route, Stop
from ..sim.graph import NavGraph
from .parse import ParsedAnswer, parse_answer
from .prompt import PromptSettings, render_system, render_user, step_values
from .record import NOT_ASKED, AgentFigures, ChosenAction, EpisodeRecord, OptionRecord, StepRecord
from .render import (
    INITIAL_PLANNING,
    NO_PLANNING,
    ActionOption,
    build_action_options,
    carry_planning,
    image_drop_order,
    prompt_images,
    render_history,
    render_image_list,
)
from .templates import PromptTemplates
from .topo_map import TopologicalMap


@dataclass(frozen=True)
class MapGPTConfig:
    """``max_images``: at most this many images a step (None: all, as the reference);
    ``over_max_images``: ``drop`` leaves out images by the drop order, ``stop`` ends
    the episode instead, as the reference does for GPT-4o past 20 images."""

    prompt: PromptSettings = field(default_factory=PromptSettings)
    stop_after: int = 3
    constrained: bool = True
    max_tokens: int = 1000
    temperature: float = 0.0
    seed: int = 0
    thought_chars: int = 1000
    planning_chars: int = 600
    distance_chars: int = 40
    max_images: int | None = None
    over_max_images: str = "drop"

    def answer_constraint(self, labels) -> AnswerConstraint:
        """The constraint on an answer to a step offering these option letters."""
        return AnswerConstraint(
            labels=tuple(labels),
            planning=self.prompt.use_planning,
            response_format=self.prompt.response_format,
            thought_chars=self.thought_chars,
            distance_chars=self.distance_chars,
            planning_chars=self.planning_chars,
        )


@dataclass
class EpisodeState:
    episode: Episode
    tmap: TopologicalMap = field(default_factory=TopologicalMap)
    history: list[str] = field(default_factory=list)
    planning: str = INITIAL_PLANNING
    steps: list[StepRecord] = field(default_factory=list)
    system: str = ""


@dataclass(frozen=True)
class PromptDraft:
    """The step's prompt before fitting: values for ``step.txt``, the images to
    attach, the labels of those that may be left out (first to go first), and what
    was already left out."""

    values: dict[str, str]
    images: tuple
    droppable: tuple[str, ...]
    left_out: tuple[str, ...] = ()


def _with_images(values: dict[str, str], images: tuple) -> dict[str, str]:
    return {**values, "images": render_image_list(images)} if "images" in values else values


def drop_images(draft: PromptDraft, labels) -> PromptDraft:
    labels = set(labels)
    kept = tuple(im for im in draft.images if im[0] not in labels)
    gone = tuple(im[0] for im in draft.images if im[0] in labels)
    return PromptDraft(_with_images(draft.values, kept), kept,
                       tuple(l for l in draft.droppable if l not in labels), draft.left_out + gone)


def cap_images(draft: PromptDraft, max_images: int | None) -> PromptDraft:
    """Leave out images by the drop order until at most ``max_images`` remain (the
    options' own images are never left out, so a step may keep more)."""
    if max_images is None or len(draft.images) <= max_images:
        return draft
    attached = {label for label, _ in draft.images}
    excess = len(draft.images) - max_images
    return drop_images(draft, [l for l in draft.droppable if l in attached][:excess])


def shrink_steps(draft: PromptDraft, history: list[str], tmap: TopologicalMap):
    """Ever smaller ``(what was done, values, images)``, for prompts longer than the
    context. Policy: leave out images one at a time by the drop order (oldest visited
    places first, then ghost places; never the options'), then drop the oldest
    history entries (keeping the last), then reduce Supplementary Info to bare place
    ids, then cut Previous Planning to 80 characters. ``what`` lists every step taken."""
    done: list[str] = []
    for label in draft.droppable:
        draft = drop_images(draft, [label])
        yield [f"images: left out {', '.join(draft.left_out)}"], draft.values, draft.images
    if draft.left_out:
        done.append(f"images: left out {', '.join(draft.left_out)}")
    values, images = draft.values, draft.images
    for k in range(1, len(history)):
        yield done + [f"history: dropped {k} oldest"], {**values, "history": render_history(history, omit_oldest=k)}, images
    if len(history) > 1:
        done.append(f"history: dropped {len(history) - 1} oldest")
    slim = {**values, "history": render_history(history, omit_oldest=max(len(history) - 1, 0))}
    ghosts = tmap.ghost_places()
    if ghosts:
        slim["supplementary"] = "\nPlaces " + ", ".join(map(str, ghosts))
    done.append("supplementary: ids only")
    yield list(done), slim, images
    yield done + ["previous planning: cut"], {**slim, "previous_planning": slim["previous_planning"][:80]}, images


def resolve_action(parsed: ParsedAnswer, options: list[ActionOption], *, step: int, stop_after: int
                   ) -> tuple[ActionOption, str | None]:
    """The option an answer chose, and the fallback taken when it names none (only
    possible unconstrained): as the reference, the first movement option before
    ``stop_after``, stop from then on."""
    chosen = next((o for o in options if o.label == parsed.action), None)
    if chosen is not None:
        return chosen, None
    moves = [o for o in options if o.kind == "move"]
    if step < stop_after and moves:
        return moves[0], "first movement option (unparseable answer before --stop-after)"
    return ActionOption(label="-", kind="stop", text="stop"), "stop (unparseable answer)"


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
        self.state = EpisodeState(episode, system=system)

    def act(self, observation: Observation) -> Action:
        st = self.state
        assert st is not None, "reset() first"
        self._observe(observation)
        options = self._options(observation)
        draft = self._draft(observation, options)
        constraint = self.config.answer_constraint(o.label for o in options) if self.config.constrained else None
        if self.config.over_max_images == "stop" and self.config.max_images is not None \
                and len(draft.images) > self.config.max_images:
            record = self._record(observation, options, "", draft.images, None, ParsedAnswer(), [],
                                  ActionOption("-", "stop", "stop"),
                                  f"stop ({len(draft.images)} images, over --max-images {self.config.max_images})")
            st.steps.append(record)
            return Stop
        capped = cap_images(draft, self.config.max_images)
        capped_note = [f"images: left out {', '.join(capped.left_out)} (--max-images {self.config.max_images})"
                       ] if capped.left_out else []
        user, images, shrunk = self._fit(PromptDraft(capped.values, capped.images, capped.droppable), constraint)
        completion = self.backend.complete(self._request(user, images, constraint, options))
        parsed = parse_answer(completion.text, [o.label for o in options], self.config.prompt.response_format)
        chosen, fallback = resolve_action(parsed, options, step=observation.step, stop_after=self.config.stop_after)
        action = self._env_action(chosen)
        route = list(action.viewpoints) if isinstance(action, Route) else []
        st.steps.append(self._record(observation, options, user, images, completion, parsed, capped_note + shrunk,
                                     chosen, fallback, route))
        self._remember(chosen, parsed)
        return action

    # --- the jobs of one step -------------------------------------------------

    def _observe(self, observation: Observation) -> None:
        scan, here = observation.state.scan, observation.state.viewpoint
        views = {n.viewpoint: self.observer.describe(scan, here, n.view_index) for n in observation.neighbours}
        self.state.tmap.update(observation, views)

    def _options(self, observation: Observation) -> list[ActionOption]:
        settings = self.config.prompt
        return build_action_options(
            self.state.tmap, observation,
            one_stage=settings.one_stage,
            stop_allowed=observation.step >= self.config.stop_after,
            global_actions=settings.global_actions,
            use_map=settings.use_map,
        )

    def _draft(self, observation: Observation, options: list[ActionOption]) -> PromptDraft:
        st, settings = self.state, self.config.prompt
        scan, here = observation.state.scan, observation.state.viewpoint
        surroundings = self.observer.surroundings(scan, here) if st.episode.task == "reverie" else ""
        images: tuple = ()
        droppable: tuple[str, ...] = ()
        if settings.one_stage:
            images = tuple(prompt_images(st.tmap, options, use_map=settings.use_map))
            attached = {label for label, _ in images}
            if settings.use_map:
                droppable = tuple(l for l in image_drop_order(st.tmap, options) if l in attached)
        values = step_values(st.episode, st.tmap, options, st.history, st.planning, surroundings, settings, images,
                             step=observation.step)
        return PromptDraft(values, images, droppable)

    def _fit(self, draft: PromptDraft, constraint: AnswerConstraint | None) -> tuple[str, tuple, list[str]]:
        """The user message and its images, shrunk by policy when prompt plus answer
        would not fit the context."""
        st = self.state
        settings, task = self.config.prompt, st.episode.task
        answer = constraint.token_budget(self.config.max_tokens) if constraint else self.config.max_tokens
        budget = self.backend.context_size - answer

        def size(user: str, attached: tuple) -> int:
            return self.backend.prompt_tokens(st.system, user, attached)

        def fits(user: str, attached: tuple) -> bool:
            return size(user, attached) <= budget

        user = render_user(self.templates, task, settings, draft.values)
        if fits(user, draft.images):
            return user, draft.images, []
        attached = draft.images
        for what, smaller, attached in shrink_steps(draft, st.history, st.tmap):
            user = render_user(self.templates, task, settings, smaller)
            if fits(user, attached):
                return user, attached, what
        raise EpisodeError(
            f"episode {st.episode.id}: the step-{len(st.steps)} prompt needs {size(user, attached)} tokens after "
            f"every shrink ({', '.join(what)}), but the context of {self.backend.context_size} leaves {budget} "
            f"beside the answer's reserve ({answer}); raise --n-ctx or lower "
            "--thought-chars / --planning-chars")

    def _request(self, user: str, images: tuple, constraint: AnswerConstraint | None,
                 options: list[ActionOption]) -> CompletionRequest:
        st, c = self.state, self.config
        return CompletionRequest(
            system=st.system,
            user=user,
            constraint=constraint,
            images=images,
            max_tokens=c.max_tokens,
            temperature=c.temperature,
            seed=c.seed + len(st.steps),
            stop_label=stop_label(options),
            step=StepView(
                episode_id=st.episode.id,
                instruction=st.episode.instruction,
                options=tuple(OfferedOption(o.label, o.kind, o.text, o.place, o.viewpoint) for o in options),
                visited_places=tuple(st.tmap.trajectory),
                scan=st.episode.scan,
                viewpoint=st.tmap.viewpoints[st.tmap.current],
            ),
        )

    def _env_action(self, chosen: ActionOption) -> Action:
        if chosen.kind == "stop":
            return Stop
        if chosen.kind == "global":
            tmap = self.state.tmap
            route = tmap.route_to(chosen.place)
            tmap.pass_through(route[1:-1])
            return Route(tuple(tmap.viewpoints[p] for p in route[1:]))
        return chosen.viewpoint

    def _record(self, observation: Observation, options: list[ActionOption], user: str, images: tuple,
                completion: Completion | None, parsed: ParsedAnswer, shrunk: list[str], chosen: ActionOption,
                fallback: str | None, route: list[str] | None = None) -> StepRecord:
        s = observation.state
        c = completion or Completion("", 0, 0, 0.0, stop_reason=NOT_ASKED)
        return StepRecord(
            step=observation.step,
            viewpoint=s.viewpoint,
            heading=s.heading,
            elevation=s.elevation,
            options=[OptionRecord.of(o) for o in options],
            prompt=user,
            images=[str(p) for _, p in images],
            raw=c.text,
            parsed=parsed,
            action=ChosenAction.of(chosen),
            tokens_in=c.tokens_in,
            tokens_out=c.tokens_out,
            cached_tokens=c.cached_tokens,
            seconds=c.seconds,
            option_scores=c.option_scores,
            stop_reason=c.stop_reason,
            shrunk=shrunk,
            fallback=fallback,
            route=route or [],
        )

    def _remember(self, chosen: ActionOption, parsed: ParsedAnswer) -> None:
        st = self.state
        st.history.append(chosen.text)
        settings = self.config.prompt
        if settings.use_planning:
            # the reference rewords "new" only in text answers, not in its JSON mode
            plan = carry_planning(parsed.planning) if settings.response_format == "text" else parsed.planning
            st.planning = plan or NO_PLANNING

    def episode_record(self) -> EpisodeRecord:
        st = self.state
        assert st is not None
        unit = self.backend.capabilities.token_unit
        return EpisodeRecord(AgentFigures.of(st.steps, unit), st.system, list(st.steps))
