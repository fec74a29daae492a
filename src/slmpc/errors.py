"""Exception types of slmpc.

Every error raised for bad user input is one of these. Each subclasses the builtin
that a caller would expect (``ValueError`` for a bad value, ``TypeError`` for a bad
type, ``RuntimeError`` for a failure while running), so ``except ValueError`` keeps
working, and each message names the argument, what was expected and what came.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class SlmpcError(Exception):
    """Base class of every exception slmpc raises on purpose."""


class ShapeError(SlmpcError, ValueError):
    """An array argument has the wrong shape."""


class ParameterError(SlmpcError, ValueError):
    """An argument has a value outside what is allowed (sign, range, definiteness)."""


class ArgumentTypeError(SlmpcError, TypeError):
    """An argument has the wrong type."""


class UnknownOptionError(SlmpcError, ValueError):
    """An unknown keyword, option name or config key was given."""


class UnknownKeywordError(UnknownOptionError, ArgumentTypeError):
    """A function or constructor got a keyword argument it does not take.

    A ``TypeError`` (as Python's own error for an unexpected keyword) and an
    :class:`UnknownOptionError`; the message names the closest valid keyword.
    """


class ConfigError(SlmpcError, ValueError):
    """A configuration file is malformed or holds a bad value (the key is named)."""


class NonFiniteStateError(SlmpcError, ValueError):
    """A measured state holds NaN or infinity."""


class NonFiniteModelError(SlmpcError, ArithmeticError):
    """A model, its linearization or its discretization produced NaN or infinity.

    Raised by :meth:`slmpc.MPC.build_problem`; inside :meth:`slmpc.MPC.step` it is
    a failed step (status ``"fallback"``), not an exception.
    """


class SizeLimitError(ParameterError):
    """A size or count (horizon, population, steps, links, sweep points) would need more
    memory than the limit allows (:mod:`slmpc.limits`); the message names the key, the
    estimate and the limit. Raised before anything of that size is allocated."""


class DetectabilityError(SlmpcError, ValueError):
    """An estimator's disturbance model cannot be seen from what is measured (the
    augmented model is not detectable, so offset-free estimation cannot work); the
    message names the mode and what to change."""


class MissingDependencyError(SlmpcError, ImportError):
    """An optional package a feature needs is not installed (the message says which extra)."""


class SolverError(SlmpcError, RuntimeError):
    """A solver could not run at all (a failed solve is a status, not this)."""


def closest(name: str, choices: Iterable[str]) -> str:
    """Return ``" (did you mean 'x'?)"`` for the closest valid name, or ``""``."""
    match = difflib.get_close_matches(str(name), list(choices), n=1, cutoff=0.5)
    return f" (did you mean {match[0]!r}?)" if match else ""


def unknown_keyword(function: str, name: str, choices: Iterable[str]) -> UnknownKeywordError:
    """Build the error for an unexpected keyword argument of ``function``."""
    choices = sorted(choices)
    return UnknownKeywordError(
        f"{function}() got an unexpected keyword argument {name!r}{closest(name, choices)}; "
        f"valid keywords: {', '.join(choices)}"
    )


def unknown_option(kind: str, name: str, choices: Iterable[str]) -> UnknownOptionError:
    """Build the error for an unknown option, listing the valid ones."""
    choices = sorted(choices)
    return UnknownOptionError(
        f"unknown {kind} {name!r}{closest(name, choices)}; expected one of {', '.join(choices)}"
    )


class UnreachableGoalError(ParameterError):
    """A task-space goal that inverse kinematics did not reach from any of its starts
    (:class:`slmpc.kinematics.InverseKinematics`): out of the arm's workspace or beyond
    its joint limits (or, the search being local, a reachable goal every start missed).
    The message gives the goal and the closest distance reached.

    Attributes
    ----------
    closest_distance : float
        Position error [m] of the best configuration found.
    q : (n,) array or None
        That configuration.
    goal : (3,) array or None
        The goal position [m].
    orientation_error : float or None
        Orientation error [rad] of ``q`` when an orientation was asked for, else None.
    """

    def __init__(self, message: str, closest_distance: float = float("nan"), q=None, goal=None,
                 orientation_error: float | None = None):
        super().__init__(message)
        self.closest_distance = float(closest_distance)
        self.q = q
        self.goal = goal
        self.orientation_error = orientation_error
