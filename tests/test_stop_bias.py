"""The navigator's decoding-time stop bias: where it applies and which tokens it lifts."""

from __future__ import annotations

import numpy as np
import pytest

from mapgpt_local.errors import ModelError
from mapgpt_local.llm.base import CompletionRequest
from mapgpt_local.navigator.expert import MOVE_OPENING, STOP_OPENING
from mapgpt_local.navigator.stop_bias import StopBias, may_open, opening_tokens


@pytest.mark.parametrize("text", ["Thought:", "Thought: ", "Thought: Done so far: 'walk past the sofa'.",
                                  "Thought: Done so far: 'walk past the sofa'. ",
                                  "Thought: I have just started, nothing of the instruction is done yet. "])
def test_the_stop_may_open_at_the_thoughts_start_and_after_a_full_stop(text):
    assert may_open(text)


@pytest.mark.parametrize("text", ["", "Thought: I", "Thought: Done so far: 'walk past",
                                  f"Thought: {STOP_OPENING}", f"Thought: {MOVE_OPENING} 'go up'. So I turn left.",
                                  "Thought: The sofa is here.\nDistance: ", '{"Thought": "'])
def test_nowhere_else(text):
    assert not may_open(text)


def test_the_tokens_that_begin_the_stop_opening_with_at_most_one_space():
    pieces = [(0, "I"), (1, " I"), (2, " I have"), (3, "  I"), (4, " It"), (5, " Next"), (6, ""), (7, " "), (8, "Ih")]
    assert opening_tokens(pieces).tolist() == [0, 1, 2]
    assert opening_tokens(pieces, MOVE_OPENING).tolist() == [5]


def request(stop_label):
    return CompletionRequest(system="", user="", constraint=None, stop_label=stop_label)


def test_the_bias_is_built_only_where_stop_is_offered_and_its_tokens_looked_up_once():
    calls = []

    def pieces():
        calls.append(1)
        return [(3, " I"), (4, " Next")]

    bias = StopBias(1.5)
    assert bias.for_request(request(None), pieces, "m") is None and not calls
    got = bias.for_request(request("A"), pieces, "m")
    assert got.tokens.tolist() == [3] and got.nats == 1.5 and got.applies is may_open
    bias.for_request(request("A"), pieces, "m")
    assert len(calls) == 1
    logits = np.zeros(5)
    assert got.apply(logits, "Thought: ") and logits.tolist() == [0, 0, 0, 1.5, 0]
    assert not got.apply(logits, "Thought: Next")


def test_a_vocabulary_without_the_opening_is_one_clear_error():
    with pytest.raises(ModelError, match="no token of tiny begins 'I have followed"):
        StopBias(1.0).for_request(request("A"), lambda: [(0, "x")], "tiny")
