"""The project's error type: every error that names a bad input (a file, a key, a value).

Each module raises its own subclass (``DataError``, ``GridError``, ``CheckpointError``,
``ManifestError``, ``ExportError``, ``ConfigError``, ...); the command-line tools catch
``BEVMTLError`` and print it as one line, ``bevmtl-<command>: error: <message>``, with exit code 2
(``bevmtl.cli.common.cli_errors``). It subclasses ``ValueError`` so that code written against the
older, plain ``ValueError`` contract keeps working.
"""

from __future__ import annotations

__all__ = ["BEVMTLError", "ConfigError"]


class BEVMTLError(ValueError):
    """A bad input: the message names the file, key or field and says what is wrong."""


class ConfigError(BEVMTLError):
    """A config value of the wrong type or out of range (the message names the key)."""
