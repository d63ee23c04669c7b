"""The source tags of a run: who ran what, from which commit, as MLflow's fluent API would set them."""

from __future__ import annotations

import contextlib
import re
import sys
from pathlib import Path


def source_tags(pipeline_file: Path | None = None) -> dict[str, str]:
    """The source tags MLflow's fluent API puts on a run (``mlflow.user``, ``mlflow.source.name``/``type``,
    ``mlflow.source.git.commit``...), from its run-context registry, so our client-made parent runs carry them too.
    Without a git commit there (the entry point is not in a checkout), the commit of the pipeline file's checkout.
    Never raises; falls back to the user and the command when the registry is not there."""
    tags: dict[str, str] = {}
    try:
        from mlflow.tracking.context.registry import resolve_tags

        tags = {str(k): str(v) for k, v in resolve_tags().items()}
    except Exception:  # noqa: BLE001 - moved in another MLflow version: the fallback below
        import getpass

        with contextlib.suppress(Exception):
            tags["mlflow.user"] = getpass.getuser()
        tags.setdefault("mlflow.source.name", sys.argv[0] if sys.argv and sys.argv[0] else "orchestrate")
        tags.setdefault("mlflow.source.type", "LOCAL")
    if "mlflow.source.git.commit" not in tags and pipeline_file is not None:
        import subprocess

        with contextlib.suppress(Exception):
            out = subprocess.run(
                ["git", "-C", str(Path(pipeline_file).resolve().parent), "rev-parse", "HEAD"],
                capture_output=True, text=True, timeout=5, check=True,
            )  # fmt: skip
            if re.fullmatch(r"[0-9a-f]{40,64}", out.stdout.strip()):
                tags["mlflow.source.git.commit"] = out.stdout.strip()
    return tags
