"""Discrete navigation on Matterport3D viewpoint graphs (no MatterSim needed)."""

from .geometry import ELEVATION_LEVELS, HEADING_BINS, normalize_angle, view_index
from .graph import GraphStore, NavGraph, load_connectivity
from .env import AgentState, NavEnv, Neighbour, Observation, Route, Stop

__all__ = [
    "AgentState", "ELEVATION_LEVELS", "GraphStore", "HEADING_BINS", "NavEnv", "NavGraph", "Neighbour",
    "Observation", "Route", "Stop", "load_connectivity", "normalize_angle", "view_index",
]
