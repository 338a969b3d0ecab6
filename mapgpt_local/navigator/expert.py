"""The expert's answer at a state: the option next on the shortest path to the goal,
the geodesic distance left, and short texts built from the true state.

Pure functions of the graph, the episode and the offered options, so a label can be
checked by hand: ``Thought`` says which part of the instruction is done and which
comes next (the instruction cut into clauses, aligned with progress by distance),
``New Planning`` names the chosen place with its direction and observation.
"""

from __future__ import annotations

import json
import math
import re
import unicodedata
from dataclasses import dataclass
from typing import Sequence

from ..data.episodes import Episode
from ..llm.base import OfferedOption
from ..sim.graph import NavGraph

_CLAUSE_BREAK = re.compile(r"[.;!?]+|,\s*(?:and\s+)?then\b|\s+and\s+then\b|,\s+and\s+(?=[a-z]+\b)", re.IGNORECASE)
# the answer grammars admit printable ASCII only, the JSON schema no '"' or '\'
_UNSAFE = re.compile(r'[^ !#-\[\]-~]')
# the words eval/stop_cues.py and eval/stop_openings.py look for: the last clause of every
# plan made one move before the goal, and the two ways a Thought opens where stop is offered
STOP_CLAUSE = "stop at the destination"
STOP_OPENING = "I have followed the whole instruction"
MOVE_OPENING = "Next:"
_NEXT_CLAUSE = re.compile(r"Next: '(.*?)'\. (?:So I|I see)")


@dataclass(frozen=True)
class ExpertAnswer:
    action: str
    distance: float
    thought: str
    planning: str


def plain_text(text: str) -> str:
    """``text`` in the characters every answer grammar admits (accents folded, quotes
    and backslashes replaced, whitespace collapsed)."""
    folded = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    folded = folded.replace('"', "'").replace("\\", "/")
    return re.sub(r"\s+", " ", _UNSAFE.sub(" ", folded)).strip()


def next_clause(answer: str) -> str | None:
    """The instruction clause an answer's Thought says comes next (``Next: '...'`` before
    its move, as the expert's short and seen-first Thoughts write it), if it names one."""
    found = _NEXT_CLAUSE.search(answer)
    return found.group(1) if found else None


def instruction_clauses(instruction: str) -> list[str]:
    """The instruction's commands in order: cut at sentence ends, ``then`` and ``, and``."""
    parts = [plain_text(p).strip(" ,") for p in _CLAUSE_BREAK.split(instruction)]
    parts = [p for p in parts if p]
    return parts or [plain_text(instruction) or "follow the instruction"]


def clauses_done(n_clauses: int, progress: float) -> int:
    """How many of ``n_clauses`` commands are done when ``progress`` (0..1) of the way is."""
    return min(n_clauses, max(0, math.floor(progress * n_clauses + 1e-9)))


def progress_along(graph: NavGraph, episode: Episode, viewpoint: str) -> float:
    """The share of the start-to-goal distance already covered, from ``viewpoint`` (0..1)."""
    total = graph.distance(episode.start, episode.goal)
    if total <= 0:
        return 1.0
    return min(1.0, max(0.0, 1.0 - graph.distance(viewpoint, episode.goal) / total))


def option_cost(graph: NavGraph, here: str, goal: str, option: OfferedOption) -> float:
    """Metres to the goal through ``option``: its hop (a neighbour's edge, a global
    move's shortest route) and the geodesic rest."""
    if option.kind == "stop":
        return graph.distance(here, goal)
    hop = graph.edge_length(here, option.viewpoint) if option.kind == "move" else graph.distance(here, option.viewpoint)
    return hop + graph.distance(option.viewpoint, goal)


def shortest_options(graph: NavGraph, here: str, goal: str, options: Sequence[OfferedOption]) -> list[OfferedOption]:
    """The options as good as the expert's, in option order: stop at the goal (where
    offered), else every option whose route to the goal is shortest. Costs are compared
    rounded to the micrometre, so float noise in two equal routes makes no difference."""
    if here == goal:
        stops = [o for o in options if o.kind == "stop"]
        if stops:
            return stops
    cost = {o.label: round(option_cost(graph, here, goal, o), 6) for o in options if o.kind != "stop"}
    if not cost:
        return []
    best = min(cost.values())
    return [o for o in options if cost.get(o.label) == best]


def expert_option(graph: NavGraph, episode: Episode, here: str, options: Sequence[OfferedOption]) -> OfferedOption:
    """Stop at the goal; elsewhere (or while stop is not offered) the option whose
    viewpoint is next on a shortest path to the goal (moves before global moves, then
    option order, on ties)."""
    best = shortest_options(graph, here, episode.goal, options)
    if not best:
        return options[0]
    return min(best, key=lambda o: o.kind != "move")


_DIRECTION = re.compile(r"^(go up to|go down to|turn left to|turn right to|turn around to|go forward to|move back to)\b")


def planned_move(option: OfferedOption, use_map: bool) -> str:
    """``turn left to Place 4`` with the map; the option's direction and observation without it."""
    text = plain_text(option.text)
    direction = _DIRECTION.match(text)
    if use_map and option.place is not None and direction:
        return f"{direction.group(1)} Place {option.place}"
    return text


THOUGHT_STYLES = ("full", "short", "seen-first")
PLAN_STYLES = ("next", "current-and-next")


def split_observation(move: str) -> tuple[str, str]:
    """``go forward to Place 4: <a hall>`` as (``go forward to Place 4``, ``<a hall>``);
    a move with no observation as (move, "")."""
    head, sep, seen = move.partition(": ")
    return (head, seen) if sep and seen.startswith("<") else (move, "")


def expert_answer(graph: NavGraph, episode: Episode, here: str, options: Sequence[OfferedOption],
                  chosen: OfferedOption | None = None, *, use_map: bool = True, thought_chars: int = 1000,
                  planning_chars: int = 600, thought_style: str = "full", plan_style: str = "next") -> ExpertAnswer:
    """The answer at ``here``; ``chosen`` (default: the expert's option) is the option
    the texts argue for, so a deliberate detour can be written in the same voice.
    ``thought_style`` ``short`` leaves out the Thought's account of what is done (the
    clause that comes next and the move stay); ``seen-first`` is ``short`` with the
    chosen option's observation written before its direction and place (``Next: '...'.
    I see <a hall>. So I go forward to Place 4.``), so the answer's first words that
    differ between options are the observation a clause is matched with, not the
    direction word. ``plan_style`` ``next`` plans the move, then the clause after the one
    it serves; ``current-and-next`` names the clause the move serves too (``go forward to
    Place 4 for '...', then '...'``), so the next prompt's Previous Planning holds the
    clause in hand beside the one after it, and telling progress is choosing between them."""
    if thought_style not in THOUGHT_STYLES:
        raise ValueError(f"thought_style must be one of {', '.join(THOUGHT_STYLES)}, not {thought_style!r}")
    if plan_style not in PLAN_STYLES:
        raise ValueError(f"plan_style must be one of {', '.join(PLAN_STYLES)}, not {plan_style!r}")
    chosen = chosen or expert_option(graph, episode, here, options)
    clauses = instruction_clauses(episode.instruction)
    done = clauses_done(len(clauses), progress_along(graph, episode, here))
    distance = graph.distance(here, episode.goal)
    if thought_style in ("short", "seen-first"):
        progress = ""
    elif done == 0:
        progress = "I have just started, nothing of the instruction is done yet. "
    else:
        progress = f"Done so far: '{clauses[done - 1]}'. "
    if chosen.kind == "stop":
        thought = f"{progress}{STOP_OPENING} and reached the destination, so I stop here."
        planning = "I am at the destination: stop."
    else:
        move = plain_text(chosen.text)
        if here == episode.goal:
            thought = f"{progress}I am at the destination, but stop is not offered yet, so I {move} and come back."
            planning = f"{planned_move(chosen, use_map)}, then come back here and stop."
        else:
            upcoming = clauses[done] if done < len(clauses) else "reach the destination and stop"
            head, seen = split_observation(move)
            # without a place number the Thought must name the whole option (navigator.agreement)
            if thought_style == "seen-first" and seen and use_map and chosen.place is not None:
                thought = f"{MOVE_OPENING} '{upcoming}'. I see {seen}. So I {head}."
            else:
                thought = f"{progress}{MOVE_OPENING} '{upcoming}'. So I {move}."
            later = clauses[done + 1] if done + 1 < len(clauses) else STOP_CLAUSE
            serves = f" for '{upcoming}'" if plan_style == "current-and-next" else ""
            planning = f"{planned_move(chosen, use_map)}{serves}, then '{later}'."
    return ExpertAnswer(chosen.label, distance, thought[:thought_chars].rstrip(), planning[:planning_chars].rstrip())


def render_answer(answer: ExpertAnswer, *, response_format: str = "text", planning: bool = True) -> str:
    """The answer as the run's grammars spell it (``grammars/answer.gbnf`` and the JSON schema)."""
    if response_format == "json":
        fields = {"Thought": answer.thought}
        if planning:
            fields["New Planning"] = answer.planning
        fields["Action"] = answer.action
        return json.dumps(fields)
    lines = [f"Thought: {answer.thought}", f"Distance: {answer.distance:.1f} m"]
    if planning:
        lines.append(f"New Planning: {answer.planning}")
    lines.append(f"Action: {answer.action}")
    return "\n".join(lines)
