"""The decoding-time stop bias of the navigators trained here (``run --stop-bias NATS``).

Where a step offers stop, a trained navigator's answer decides it in the Thought's
first words: the expert's stop opens ``I have followed the whole instruction`` and
its move ``Next:`` (after the progress clause in the full Thought style;
``expert.expert_answer``), and the Action letter follows what the Thought began.
``eval/stop_openings.py`` measured that training runs which lose the stop still
rank the stop states above the move states but lean away from stopping at all of
them. So the bias adds NATS to the logits of the tokens that begin the stop
opening at each sentence start of the Thought before either opening is written,
only at steps that offer stop; the answer then runs free. Where the opening's first
token carries its margin (log p(stop opening) - log p(move opening)), the answer
opens with the stop exactly where margin + NATS > 0.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from ..decoding.loop import OpeningBias
from ..errors import ModelError
from .expert import MOVE_OPENING, STOP_OPENING

_THOUGHT_SO_FAR = re.compile(r"\s*Thought:(.*)\Z", re.S)


def may_open(text: str) -> bool:
    """True where the next token may begin the stop or move opening: on the text
    answer's Thought line, at its start or after a full stop, before either opening
    is written."""
    thought = _THOUGHT_SO_FAR.match(text)
    if thought is None:
        return False
    body = thought.group(1)
    if "\n" in body or STOP_OPENING in body or MOVE_OPENING in body:
        return False
    sentence = body.rstrip(" ")
    return sentence == "" or sentence.endswith(".")


def opening_tokens(pieces: Iterable[tuple[int, str]], opening: str = STOP_OPENING) -> np.ndarray:
    """The ids of the tokens whose text, after at most one leading space, is a
    nonempty beginning of ``opening`` (``I``, `` I``, `` I have`` ...)."""
    found = []
    for token, piece in pieces:
        word = piece[1:] if piece.startswith(" ") else piece
        if word and opening.startswith(word):
            found.append(token)
    return np.array(sorted(found), dtype=np.int64)


@dataclass
class StopBias:
    """``nats`` on the stop opening, for one engine's vocabulary (looked up once)."""

    nats: float
    _tokens: np.ndarray | None = field(default=None, init=False, repr=False)

    def for_request(self, request, pieces: Callable[[], Iterable[tuple[int, str]]], model: str) -> OpeningBias | None:
        """The bias of one completion: none where the step offers no stop (or NATS is 0)."""
        if not self.nats or request.stop_label is None:
            return None
        if self._tokens is None:
            tokens = opening_tokens(pieces())
            if tokens.size == 0:
                raise ModelError(f"--stop-bias: no token of {model} begins {STOP_OPENING!r}")
            self._tokens = tokens
        return OpeningBias(self._tokens, self.nats, may_open)
