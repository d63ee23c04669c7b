"""The read side: runs of an experiment found by tags and status, as plain values."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field


@dataclass
class RunSummary:
    """A run as find_runs reports it (plain values, no MLflow entities)."""

    run_id: str
    run_name: str
    experiment_id: str
    status: str
    start_time: int | None
    end_time: int | None
    tags: dict[str, str] = field(default_factory=dict)
    params: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)


def run_filter(tags: Mapping[str, str] | None = None, status: str | None = None, filter_string: str = "") -> str:
    """An MLflow search filter: ``filter_string`` AND each tag equal to its value AND the status."""
    clauses = [filter_string] if filter_string else []
    for key, value in (tags or {}).items():
        clauses.append(f"tags.`{key}` = '{str(value).replace(chr(39), '')}'")
    if status:
        clauses.append(f"attributes.status = '{status.upper()}'")
    return " AND ".join(clauses)


def find_runs(client, experiment: str, filter_string: str = "", max_results: int = 1000) -> list[RunSummary]:
    """Runs of ``experiment`` matching ``filter_string`` (see :func:`run_filter`), newest first ([] for an unknown
    experiment); raises what the client raises."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    runs = client.search_runs(
        [exp.experiment_id],
        filter_string,
        max_results=max_results,
        order_by=["attributes.start_time DESC"],
    )
    return [
        RunSummary(
            run_id=r.info.run_id,
            run_name=r.info.run_name,
            experiment_id=r.info.experiment_id,
            status=r.info.status,
            start_time=r.info.start_time,
            end_time=r.info.end_time,
            tags=dict(r.data.tags),
            params=dict(r.data.params),
            metrics=dict(r.data.metrics),
        )
        for r in runs
    ]
