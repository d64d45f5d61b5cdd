"""Exceptions raised for bad input, each naming what was wrong."""

from __future__ import annotations


class DimctrlError(Exception):
    """Base class of the library's own errors; the CLI prints these without a traceback."""


class Interrupted(DimctrlError):
    """Work stopped on a signal (SIGINT, SIGTERM) at the user's request; a sweep that meets
    it stops too instead of going on with its next cell."""


class ScenarioError(DimctrlError, ValueError):
    """A scenario file is malformed or does not fit the environment it is applied to."""


class ArtifactError(DimctrlError, ValueError):
    """A saved policy or checkpoint is missing, corrupt, or does not match what is asked."""


class ObservationError(DimctrlError, ValueError):
    """An observation given to a policy or controller has the wrong shape or is not finite."""


class ControllerError(DimctrlError, ValueError):
    """A controller or robot description that cannot work (shapes, weights, ranges,
    stabilisability, a state the robot did not give)."""


class UnknownNameError(DimctrlError, KeyError):
    """An environment, scenario or algorithm name is not known.

    Subclasses ``KeyError`` for callers that look names up, but prints its message plainly.
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def refuse_copy(what: str, keep: str = "") -> TypeError:
    """The error for pickling or copying a controller, which holds MuJoCo simulators and solver
    workspaces; ``keep`` says what to keep instead."""
    instead = f"; {keep}" if keep else "; build a new one from the same artifact"
    return TypeError(f"a {what} cannot be pickled or copied (it holds simulators and solvers){instead}")
