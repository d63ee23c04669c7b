"""Orchestrator: YAML stage graphs, workspace store, MLflow tracking, runner and CLI."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("esnet-orchestrator")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"
