"""Errors a user can act on: each names the file, field or id at fault."""


class MapGPTError(Exception):
    """Base class for every error this package raises on purpose."""


class DataError(MapGPTError):
    """A data file is missing, malformed, or refers to something that does not exist."""


class IllegalActionError(MapGPTError):
    """The agent asked the simulator for a move that is not available."""


class ModelError(MapGPTError):
    """A model file is missing or unusable, or a backend cannot run."""


class EpisodeError(MapGPTError):
    """One episode cannot be run to the end (its prompt does not fit the context after
    every shrink, the model failed on it): the runner records it and goes on."""
