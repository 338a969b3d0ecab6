"""Agents behind one interface; MapGPT registers itself as one more."""

from .base import Agent
from .baselines import OracleAgent, RandomAgent, ShortestPathAgent

BASELINES = {"oracle": OracleAgent, "shortest": ShortestPathAgent, "random": RandomAgent}

__all__ = ["Agent", "BASELINES", "OracleAgent", "RandomAgent", "ShortestPathAgent"]
