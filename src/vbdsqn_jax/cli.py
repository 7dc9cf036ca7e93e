"""What the command-line entry points (`sweep`, `merge`, `evaluate`) share: the usage
error and its exit code.

A usage error is one sentence naming what was wrong and what is allowed, printed as
`error: ...` with exit code `EXIT_USAGE` and no traceback; each entry point catches it
(with its own library errors) in its `main`.
"""

from __future__ import annotations

import argparse

EXIT_USAGE = 2  # argparse's own code for a bad command line


class UsageError(Exception):
    """A mistake on the command line; the message is one sentence."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are a `UsageError` (one line, exit 2 in `main`),
    not argparse's usage dump and exit."""

    def error(self, message: str):
        raise UsageError(f"{message} (see --help)")
