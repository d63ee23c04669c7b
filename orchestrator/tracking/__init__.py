"""MLflow tracking for the orchestrator: batched metrics, short timeouts, and an offline spool.

Training must never wait on, or die from, the tracking server. Every MLflow call goes through one sender: when
the server cannot be reached the operation is appended to a JSON-lines spool in the workspace
(``<workspace>/tracking/spool``), one warning is printed per outage, and the spool is replayed later: by the
tracker itself once the server answers again (probed every ``retry_after_s``), or by ``orchestrate sync``.

Invariants the runner can rely on:

- Every public method of :class:`Tracker` returns promptly and never raises; its constructor does no I/O
  (:meth:`Tracker.open` connects, and the first operation opens a tracker not opened yet).
- A run that could not be created gets a ``local-<hex>`` placeholder id; replay creates the real run and records
  placeholder -> real id in the spool folder, so the placeholder stays usable (also as ``resume_run_id``).
- A (metric key, step) reaches MLflow at most once per run: points whose step is not above the highest step already
  recorded for that key (in MLflow or in the spool) are dropped, so re-logging the steps after a checkpoint on
  resume is harmless. Call :meth:`Tracker.flush` before writing a checkpoint so no point older than the
  checkpoint is only in memory when the process dies.

Modules: ``common`` (names, limits, error classes), ``store`` (URIs, store creation, damage check), ``spool`` (the
on-disk journal), ``remote`` (the MLflow client, placeholder ids), ``operations`` (operation name -> MLflow calls),
``sender`` (online/offline state, metric batching, the background thread), ``replay`` (draining the spool),
``queries`` (find_runs), ``system_metrics``, ``source`` (source tags) and ``tracker`` (the facade).

Only the orchestrator imports this package (``esnet/`` and ``stages/`` never import mlflow).
"""

from .common import (
    DATASET_CONTEXT_TAG,
    END_STATUSES,
    EXPERIMENT_KIND,
    EXPERIMENT_KIND_TAG,
    LOCAL_ID_TAG,
    PARENT_TAG,
    PLACEHOLDER_PREFIX,
    SyncReport,
    is_store_damage,
    print_to_stderr,
)
from .queries import RunSummary
from .source import source_tags
from .store import artifact_root, damaged_store_message, ensure_store, store_damage, tracking_uri
from .tracker import Tracker

__all__ = [
    "DATASET_CONTEXT_TAG",
    "END_STATUSES",
    "EXPERIMENT_KIND",
    "EXPERIMENT_KIND_TAG",
    "LOCAL_ID_TAG",
    "PARENT_TAG",
    "PLACEHOLDER_PREFIX",
    "RunSummary",
    "SyncReport",
    "Tracker",
    "artifact_root",
    "damaged_store_message",
    "ensure_store",
    "is_store_damage",
    "print_to_stderr",
    "source_tags",
    "store_damage",
    "tracking_uri",
]
