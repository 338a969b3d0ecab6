"""The one decoding loop and its matchers, on a scripted token source (no model)."""

from __future__ import annotations

import numpy as np
import pytest

from mapgpt_local.decoding import AnswerConstraint, FreeText, OpeningBias, OutlinesMatcher, decode_answer
from mapgpt_local.decoding.matchers import apply_bitmask
from tests.conftest import require

VOCAB = ["<eos>", "Action", ":", " ", "A", "B", "x", "y", "\n", "Thought: ", "Distance: ", "Action: "]
VOCAB += sorted(set("ThougtDisancActio") - set(VOCAB))  # single letters: outlines-core wants every character spelled
TOKEN = {t: i for i, t in enumerate(VOCAB)}


class ScriptedSource:
    """Logits that prefer ``wants[i]`` at answer position i; records every feed."""

    def __init__(self, wants: list[str], second: dict[int, str] | None = None):
        self.wants, self.second, self.fed, self.position = wants, second or {}, [], 0

    def logits(self) -> np.ndarray:
        logits = np.zeros(len(VOCAB), dtype=np.float32)
        want = self.wants[min(self.position, len(self.wants) - 1)]
        logits[TOKEN[want]] = 5.0
        if self.position in self.second:
            logits[TOKEN[self.second[self.position]]] = 4.0
        return logits

    def feed(self, tokens: list[int]) -> None:
        self.fed.append(list(tokens))
        self.position += len(tokens)

    def is_end(self, token: int) -> bool:
        return token == 0

    def text(self, tokens: list[int]) -> str:
        return "".join(VOCAB[t] for t in tokens)


class ListMatcher:
    """Allows one fixed sequence; forces the tokens named in ``forced`` positions."""

    def __init__(self, allowed: list[str], forced_at: set[int] = frozenset()):
        self.allowed, self.forced_at, self.at, self.masked = [TOKEN[t] for t in allowed], forced_at, 0, 0

    def forced_tokens(self):
        return [self.allowed[self.at]] if self.at in self.forced_at else []

    def accepts(self, token):
        return self.at < len(self.allowed) and token == self.allowed[self.at]

    def mask(self, logits):
        self.masked += 1
        keep = logits[self.allowed[self.at]]
        logits[:] = -np.inf
        logits[self.allowed[self.at]] = keep

    def advance(self, tokens, text):
        self.at += len(tokens)

    def done(self):
        return self.at == len(self.allowed)


def run(source, matcher, budget=20, **kw):
    return decode_answer(source, matcher, budget=budget, temperature=0.0, rng=np.random.default_rng(0), **kw)


def test_a_draw_the_matcher_accepts_is_kept_and_a_refused_one_redrawn_under_the_mask():
    source = ScriptedSource(["x", "y", "B"], second={2: "A"})
    matcher = ListMatcher(["x", "y", "A"])
    answer = run(source, matcher)
    assert answer.text == "xyA" and answer.stop_reason == "stop"
    assert matcher.masked == 1  # only position 2, where the model preferred B


def test_forced_tokens_skip_sampling_and_the_end_token_stops_without_advancing():
    source = ScriptedSource(["x", "x", "x", "<eos>"])
    matcher = ListMatcher(["x", "y", "x", "<eos>"], forced_at={1})
    answer = run(source, matcher)
    assert answer.tokens == [TOKEN["x"], TOKEN["y"], TOKEN["x"]] and answer.stop_reason == "stop"
    assert source.fed == [[TOKEN["x"]], [TOKEN["y"]], [TOKEN["x"]]]
    assert matcher.at == 3  # the end token was not given to the matcher


class RunMatcher(ListMatcher):
    """Forces the next ``run`` allowed tokens at once at the positions in ``forced_at``."""

    def __init__(self, allowed, forced_at, run=2):
        super().__init__(allowed, forced_at)
        self.run = run

    def forced_tokens(self):
        return self.allowed[self.at:self.at + self.run] if self.at in self.forced_at else []


@pytest.mark.parametrize("mode, fed", [("one-at-a-time", [["x"], ["y"], ["y"], ["x"]]),
                                       ("batch", [["x"], ["y", "y"], ["x"]])])
def test_forced_tokens_are_evaluated_as_drawn_ones_unless_batched(mode, fed):
    source = ScriptedSource(["x", "x", "x", "x", "<eos>"])
    answer = run(source, RunMatcher(["x", "y", "y", "x", "<eos>"], forced_at={1}), forced_tokens=mode)
    assert answer.text == "xyyx" and answer.stop_reason == "stop"
    assert source.fed == [[TOKEN[t] for t in batch] for batch in fed]


def test_an_unknown_way_of_feeding_forced_tokens_is_refused():
    with pytest.raises(ValueError, match="forced_tokens must be one of"):
        run(ScriptedSource(["x"]), FreeText(), forced_tokens="all")


def test_the_budget_cuts_an_answer_short_and_says_so():
    answer = run(ScriptedSource(["x"]), FreeText(), budget=4)
    assert answer.tokens == [TOKEN["x"]] * 4 and answer.stop_reason == "length"


def test_unconstrained_text_ends_at_the_action_line():
    source = ScriptedSource(["x", "\n", "Action: ", "B", "y", "y"])
    answer = run(source, FreeText())
    assert answer.text == "x\nAction: B" and answer.stop_reason == "stop"


def test_option_scores_are_read_from_the_raw_logits_at_the_action_slot():
    source = ScriptedSource(["Action: ", "B"], second={1: "A"})
    answer = run(source, ListMatcher(["Action: ", "A"]), labels=("A", "B"),
                 letter_tokens=lambda: {"A": TOKEN["A"], "B": TOKEN["B"]})
    assert answer.text == "Action: A"  # the mask chose A
    p_b = np.exp(5.0) / (np.exp(5.0) + np.exp(4.0))
    assert answer.option_scores == pytest.approx({"A": 1 - p_b, "B": p_b})  # the model's own preference


def test_an_opening_bias_turns_the_draw_only_where_its_text_applies_and_past_its_margin():
    at_start = lambda text: text == ""  # noqa: E731
    # x leads y by 1 nat at position 0 (and at every later one: wants x, second y)
    source = lambda: ScriptedSource(["x", "x", "<eos>"], second={0: "y", 1: "y"})  # noqa: E731
    y = np.array([TOKEN["y"]])
    assert run(source(), FreeText(), budget=2, bias=OpeningBias(y, 0.9, at_start)).text == "xx"
    assert run(source(), FreeText(), budget=2, bias=OpeningBias(y, 1.1, at_start)).text == "yx"  # position 1 untouched
    assert run(source(), FreeText(), budget=2, bias=OpeningBias(y, 1.1, lambda text: True)).text == "yy"


def test_an_opening_bias_leaves_the_constraint_and_the_option_scores_alone():
    source = ScriptedSource(["Action: ", "A"], second={1: "B"})
    answer = run(source, ListMatcher(["Action: ", "B"]), labels=("A", "B"),
                 letter_tokens=lambda: {"A": TOKEN["A"], "B": TOKEN["B"]},
                 bias=OpeningBias(np.array([TOKEN["A"]]), 10.0, lambda text: True))
    assert answer.text == "Action: B"  # the matcher still decides
    p_a = np.exp(5.0) / (np.exp(5.0) + np.exp(4.0))
    assert answer.option_scores == pytest.approx({"A": p_a, "B": 1 - p_a})  # unbiased


def test_one_option_has_probability_one_without_reading_logits():
    answer = run(ScriptedSource(["Action: ", "A"]), ListMatcher(["Action: ", "A"], forced_at={0, 1}), labels=("A",),
                 letter_tokens=lambda: pytest.fail("no logits are needed for a single option"))
    assert answer.option_scores == {"A": 1.0}


def test_apply_bitmask_leaves_only_the_set_bits():
    logits = np.zeros(40, dtype=np.float32)
    mask = np.zeros(2, dtype=np.uint32)
    mask[0] = (1 << 3) | (1 << 31)
    mask[1] = 1 << 1  # token 33
    apply_bitmask(logits, mask.tobytes())
    assert np.flatnonzero(np.isfinite(logits)).tolist() == [3, 31, 33]


def test_outlines_matcher_holds_a_free_text_field_to_its_bound():
    outlines_core = require("outlines_core", extra="hf")
    texts = {t: [i] for i, t in enumerate(VOCAB) if i}
    vocabulary = outlines_core.Vocabulary(0, texts)
    index = outlines_core.Index(r"Thought: [xy]+\nAction: (?:A|B)", vocabulary)
    constraint = AnswerConstraint(labels=("A", "B"), planning=False, thought_chars=3)
    ending = lambda end: np.array([i for t, (i,) in texts.items() if end in t])  # noqa: E731
    matcher = OutlinesMatcher(outlines_core.Guide(index), constraint, ending)
    # the model would write "x" forever; the bound ends the thought after three characters
    source = ScriptedSource(["Thought: ", "x", "x", "x", "x", "Action: ", "B", "<eos>"])
    answer = run(source, matcher)
    assert answer.text == "Thought: xxx\nAction: B" and answer.stop_reason == "stop"
