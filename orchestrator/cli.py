"""The `orchestrate` command line."""

from __future__ import annotations

import click

from orchestrator import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="orchestrate")
def main() -> None:
    """Train ESNet stereo networks through dataset schedules declared in YAML."""
