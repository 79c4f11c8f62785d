"""The vitrude exception family.

Every error a user can cause (a bad file, a typo in a config, a bag without the topics we need)
is a :class:`VitrudeError`. Only :mod:`vitrude.cli` turns them into a one-line message and an exit
code; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class VitrudeError(Exception):
    """Base of all user-facing vitrude errors. ``exit_code`` is what the CLI exits with."""

    exit_code: int = 2


class ConfigError(VitrudeError):
    """A configuration or scene file is malformed: unknown key, wrong type, value out of range."""


class BagError(VitrudeError):
    """A bag is missing, corrupt, empty, or lacks the topics vitrude needs."""

    exit_code = 3


class ImageDecodeError(VitrudeError):
    """An image message or file cannot be decoded (corrupt JPEG, unknown encoding)."""

    exit_code = 3


class OutputError(VitrudeError):
    """An output location cannot be written (exists and is not ours, or not writable)."""

    exit_code = 4
