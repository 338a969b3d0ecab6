"""Errors a user can act on: each names the file, field or id at fault.

The convention: what a user gave (a file, a flag, an id, a model) raises a
MapGPTError, which the command line prints as one line and exits 2 on; a function
called wrongly by code (a list of the wrong length, an unknown keyword value) raises
Python's own ValueError or TypeError, as the standard library does: that is a bug to
fix in the caller, and its traceback is what its author needs."""


class MapGPTError(Exception):
    """Base class of the errors a user can act on (see the module's convention)."""


class DataError(MapGPTError):
    """A data file is missing, malformed, or refers to something that does not exist."""


class IllegalActionError(MapGPTError):
    """The agent asked the simulator for a move that is not available."""


class ModelError(MapGPTError):
    """A model file is missing or unusable, or a backend cannot run."""


class EpisodeError(MapGPTError):
    """One episode cannot be run to the end (its prompt does not fit the context after
    every shrink, the model failed on it): the runner records it and goes on."""


def require(what: str, extra: str, *modules: str) -> None:
    """Refuse in one line, naming the extra to install, when a module ``what`` needs
    is missing (before any work starts, rather than a traceback halfway through)."""
    import importlib.util

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise MapGPTError(f"{what} needs {', '.join(missing)}, in the [{extra}] extra: pip install -e '.[{extra}]'")
