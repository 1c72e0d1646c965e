"""The project's error and warning types.

Every problem a user can cause (bad file, bad argument, bad data) is raised as
:class:`CubliError` with a one-line message naming the file, signal or argument and
what is wrong. The CLI turns it into one line on stderr and exit code 2.
"""

from __future__ import annotations


class CubliError(Exception):
    """A problem caused by the user's input; the message is one line, shown as is."""


class CubliWarning(UserWarning):
    """A recoverable problem in the user's input (recorded in the output's metadata)."""
