"""python -m orchestrator: the orchestrate command."""

from orchestrator.cli import main

main()
