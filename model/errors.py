"""Errors that mean "the input is wrong", as opposed to a bug.

Every stage raises :class:`InputError` (or a subclass) with one line that names the
file, key, option or value at fault; the command line turns it into exit status 2.
"""

from __future__ import annotations

__all__ = ["InputError", "SetupError"]


class InputError(ValueError):
    """Bad input from the user: a file, a key, an option or a value. Exit status 2."""


class SetupError(InputError):
    """A setup file that is not valid TOML or breaks the contract of DESIGN.md."""
