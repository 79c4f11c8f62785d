"""Errors of the :mod:`slam` package.

``slam`` may not import ``vitrude`` (dependency rule), so it has its own root, :class:`SlamError`.
The vitrude CLI treats it exactly like ``VitrudeError``: one message, nonzero exit.
"""

from __future__ import annotations

from collections.abc import Iterable


class SlamError(Exception):
    """Base of all errors raised by :mod:`slam` for bad input."""

    exit_code: int = 2


class RecordError(SlamError, ValueError):
    """A record was built with the wrong shape, dtype, unit or ordering."""


class TrajectoryFileError(SlamError):
    """A trajectory or map file cannot be read: wrong columns, non-numeric, unsorted stamps."""


class OptimizerError(SlamError):
    """GTSAM could not solve the graph (an indeterminate or diverged system): most often a wrong
    association or an observation far outside its noise."""


def check_settings(section: str, checks: Iterable[tuple[bool, str]]) -> None:
    """Raise a :class:`RecordError` "``section``: message" for the first check that fails."""
    for ok, message in checks:
        if not ok:
            raise RecordError(f"{section}: {message}")
