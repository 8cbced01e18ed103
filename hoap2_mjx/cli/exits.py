"""Exit codes of the command line and the one way a bad input ends a command."""

from __future__ import annotations

import sys

import click

EXIT_BAD_INPUT = 2  # usage error (click) or an invalid config / sweep / study file
EXIT_RENDER_UNAVAILABLE = 3  # rendering unavailable (the other outputs are still written)


def config_error(exc: Exception) -> None:
    """Print the one-line message of a bad or missing input file and exit 2."""
    click.echo(f"error: {exc}", err=True)
    sys.exit(EXIT_BAD_INPUT)
