"""Per-step answer constraints rendered from the grammar files in grammars/."""

from .constraint import AnswerConstraint, render_gbnf, render_json_schema, render_lark, render_regex

__all__ = ["AnswerConstraint", "render_gbnf", "render_json_schema", "render_lark", "render_regex"]
