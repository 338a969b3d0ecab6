"""Constrained decoding: the answer constraint rendered from grammars/, the token
matchers that enforce it, and the one decoding loop over them."""

from .constraint import AnswerConstraint, render_gbnf, render_json_schema, render_lark, render_regex
from .loop import DecodedAnswer, OpeningBias, TokenSource, decode_answer
from .matchers import FreeText, LLGuidanceMatcher, OutlinesMatcher, TokenMatcher

__all__ = ["AnswerConstraint", "DecodedAnswer", "FreeText", "LLGuidanceMatcher", "OpeningBias", "OutlinesMatcher",
           "TokenMatcher", "TokenSource", "decode_answer", "render_gbnf", "render_json_schema", "render_lark", "render_regex"]
