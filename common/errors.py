"""The project's own error base class: a mistake in input, config, files or messages, not a bug.

Every ``asrse3`` command turns an ``Asrse3Error`` into one line on stderr and exit code 2
(``common.cli.command``); any other exception is a programming error and keeps its traceback.
Subclasses also derive from ``ValueError`` where they replace one, so existing ``except ValueError`` keep working.
"""

from __future__ import annotations


class Asrse3Error(Exception):
    """A user-facing error; the message names what is wrong and, where it can, what to do next."""


class UsageError(Asrse3Error, ValueError):
    """A command-line argument or a combination of settings that cannot work."""


class TransportError(Asrse3Error):
    """A Zenoh session could not be opened with the configured endpoints."""
