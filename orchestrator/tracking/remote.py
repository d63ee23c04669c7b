"""The MLflow side of a tracker: its client (made on first use), the placeholder -> real run id map, and what is
cached about the store (experiment ids, the highest step MLflow has per metric key)."""

from __future__ import annotations

import hashlib
import math
import os
import re
from collections.abc import Callable
from pathlib import Path

from .common import (
    EXPERIMENT_KIND,
    EXPERIMENT_KIND_TAG,
    MAX_PARAMS_TAGS_PER_BATCH,
    PARENT_TAG,
    PLACEHOLDER_PREFIX,
    Unresolved,
    Warnings,
    chunks,
    error_code,
)
from .spool import Spool
from .store import artifact_root, ensure_store, is_http

# MLflow's HTTP settings we give short defaults; a value the user exported is kept.
HTTP_DEFAULTS = ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR",
                 "MLFLOW_HTTP_REQUEST_BACKOFF_JITTER")  # fmt: skip
_env_set_by_us: dict[str, str] = {}  # MLFLOW_HTTP_REQUEST_* values this process wrote (not the user's)


def _env_default(name: str, value: str) -> None:
    """Set an environment variable unless the user set it (a value we wrote earlier may be replaced)."""
    current = os.environ.get(name)
    if current is not None and _env_set_by_us.get(name) != current:
        return
    os.environ[name] = value
    _env_set_by_us[name] = value


def _slug(name: str) -> str:
    base = re.sub(r"[^\w.-]+", "_", name).strip("._")[:80] or "experiment"
    return f"{base}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"


class Remote:
    """One tracking URI as a tracker sees it. Nothing here touches the network or the disk until asked."""

    def __init__(
        self, workspace: Path, uri: str, spool: Spool, warnings: Warnings, *, timeout_s: float, retries: int
    ) -> None:
        self.workspace, self.uri, self.spool, self.warnings = workspace, uri, spool, warnings
        self.timeout_s, self.retries = timeout_s, retries
        self.probe_error: BaseException = ConnectionError("no answer")
        self.sent_max: dict[str, dict[str, int]] = {}  # real run id -> key -> highest step MLflow has
        self.experiments: dict[str, str] = {}
        self.map: dict[str, str] = {}  # placeholder -> real run id
        self.on_mapping: Callable[[str, str], None] | None = None  # told of each placeholder -> real id learned
        self._client = None

    def configure_http(self) -> None:
        # MLflow reads these on every request (mlflow.utils.rest_utils.http_request), so setting them here is
        # enough; they are process-wide, which is what an orchestrator process wants anyway.
        # Only defaults: a value the user exported (e.g. a longer timeout for a slow server) is kept.
        retries, timeout = str(max(0, self.retries)), str(max(1, math.ceil(self.timeout_s)))  # an int in MLflow
        for name, value in zip(HTTP_DEFAULTS, (retries, timeout, "0", "0"), strict=True):
            _env_default(name, value)
        # MLflow prints two "View run ... at" lines per ended run on stdout; the CLI's stdout is its own.
        os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")

    def client(self):
        if self._client is None:
            from mlflow import MlflowClient

            ensure_store(self.workspace, self.uri)  # never let MlflowClient migrate a fresh SQLite file unlocked
            self._client = MlflowClient(tracking_uri=self.uri)
        return self._client

    def reachable(self) -> bool:
        """Cheap liveness probe (any HTTP answer counts), so a dead server costs seconds, not a request timeout."""
        if not is_http(self.uri):
            return True
        import requests

        try:
            requests.get(self.uri.rstrip("/") + "/health", timeout=min(self.timeout_s, 2.0))
            return True
        except requests.RequestException as exc:
            self.probe_error = exc
            return False

    # ------------------------------------------------------------------------------------------ placeholder ids

    def resolve(self, run_id: str | None) -> str | None:
        """Real MLflow id of ``run_id``; None for a placeholder whose run does not exist yet."""
        if not run_id or not run_id.startswith(PLACEHOLDER_PREFIX):
            return run_id
        real = self.map.get(run_id)
        if real is None:
            # Another process (or `orchestrate sync`) may have replayed it since: re-read the map if it grew.
            for local, other in self.spool.mapping(self.uri).items():
                if local not in self.map:
                    self.learn_mapping(local, other)
            real = self.map.get(run_id)
        return real

    def canonical(self, run_id: str) -> str:
        """The key of a run's bookkeeping: its real id once known, else the placeholder."""
        return self.resolve(run_id) or run_id

    def real(self, run_id: str) -> str:
        real = self.resolve(run_id)
        if real is None:
            raise Unresolved(f"run {run_id} was never created")
        return real

    def refs_resolved(self, record: dict) -> bool:
        return all(
            self.resolve(record.get(ref)) is not None for ref in ("run", "parent") if record.get(ref) is not None
        )

    def learn_mapping(self, local: str, real: str) -> None:
        self.map[local] = real
        if self.on_mapping is not None:
            self.on_mapping(local, real)

    def record_mapping(self, local: str, real: str) -> None:
        """A replay created the run of ``local``: persist the mapping for other processes, and learn it."""
        self.spool.add_mapping(self.uri, local, real)
        self.learn_mapping(local, real)

    # ------------------------------------------------------------------------------------------------ the store

    def server_steps(self, real: str) -> dict[str, int]:
        """key -> highest step MLflow has for the run (get_metric_history per key, once per run)."""
        steps = self.sent_max.get(real)
        if steps is None:
            client = self.client()
            steps = {}
            for key in client.get_run(real).data.metrics:
                history = client.get_metric_history(real, key)
                if history:
                    steps[key] = max(m.step for m in history)
            self.sent_max[real] = steps
        return steps

    def experiment_id(self, name: str) -> str:
        if name in self.experiments:
            return self.experiments[name]
        client = self.client()
        exp = client.get_experiment_by_name(name)
        if exp is None:
            location = None if is_http(self.uri) else (artifact_root(self.workspace) / _slug(name)).as_uri()
            try:
                exp_id = client.create_experiment(
                    name, artifact_location=location, tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND}
                )
            except Exception as exc:
                if error_code(exc) != "RESOURCE_ALREADY_EXISTS":  # another process created it just now
                    raise
                exp = client.get_experiment_by_name(name)
                exp_id = exp.experiment_id
        else:
            exp_id = exp.experiment_id
            if exp.lifecycle_stage == "deleted":
                client.restore_experiment(exp_id)
        if exp is not None and EXPERIMENT_KIND_TAG not in exp.tags:  # ours from before the tag; a user's kind stays
            client.set_experiment_tag(exp_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
        self.experiments[name] = exp_id
        return exp_id

    def parent_tag(self, record: dict) -> dict[str, str]:
        parent = record.get("parent")
        if not parent:
            return {}
        real = self.resolve(parent)
        if real is None:  # its creation was dropped: keep the child, without the link
            message = f"tracking: parent run {parent} was never created; run left unlinked"
            self.warnings.once(f"parent:{parent}", message)
            return {}
        return {PARENT_TAG: real}

    def log_batch(self, run_id: str, params: dict | None = None, tags: dict | None = None) -> None:
        from mlflow.entities import Param, RunTag

        client = self.client()
        for chunk in chunks([Param(k, v) for k, v in (params or {}).items()], MAX_PARAMS_TAGS_PER_BATCH):
            client.log_batch(run_id, params=chunk, synchronous=True)
        for chunk in chunks([RunTag(k, v) for k, v in (tags or {}).items()], MAX_PARAMS_TAGS_PER_BATCH):
            client.log_batch(run_id, tags=chunk, synchronous=True)
