"""Backends behind one interface; heavy libraries are imported only when chosen."""

from .base import Backend, Completion, CompletionRequest
from .simple import RuleBackend, ScriptedBackend

BACKENDS = ("llama-cpp", "transformers", "scripted", "rule")

__all__ = ["BACKENDS", "Backend", "Completion", "CompletionRequest", "RuleBackend", "ScriptedBackend"]
