"""`orchestrate compare`: one row per schedule, final metrics as mean ± std over seeds, compute and savings."""

from __future__ import annotations

import csv
import io
import json
import statistics

from .console import table
from .store import Workspace, workspace_path

# Default columns: the headline numbers of each evaluate stage (others with --metric, e.g. eval/bad1).
HEADLINE = ("epe", "d1_all", "d1_bg", "d1_fg", "bad3", "mask_auc", "mask_iou")


def _headline_order(name: str) -> tuple[int, str]:
    prefix, _, metric = name.rpartition("/")
    return (HEADLINE.index(metric) if metric in HEADLINE else len(HEADLINE), prefix)


def rows_for(pipelines, workspace, overrides=(), seeds=()) -> tuple[list[dict], list[str]]:
    """One row per pipeline file. Plain: each seed's run of the file as it reads now; where the seed's last run
    is another variant (a `run --set`, or the file edited since) and the file's own evaluations are not done here,
    that last run, its seed listed under `other_variant`. With `overrides`/`seeds` (as given to `run`): that
    variant's runs only, found by stage key."""
    from .spec import load_pipeline

    ws = Workspace(workspace_path(workspace))
    rows, metric_names = [], []
    for path in pipelines:
        spec = load_pipeline(path, overrides)
        other: list[int] = []
        if overrides or seeds:
            found = _runs(ws, [spec.with_seed(s) for s in seeds or _seeds_run(ws, spec)])
        else:
            records = [r for r in ws.pipeline_records(spec.name) if r.finished] if ws.exists else []
            found = []
            for r in records:
                seeded = spec.with_seed(r.seed)
                keys = _keys(seeded)
                metrics = r.metrics or {}
                if not _same_run(r, keys):
                    # A `run --set` replaced the seed's record: the file's own run is read from its stages' records.
                    own = _from_stages(ws, seeded, keys)
                    if own is None:
                        other.append(r.seed)
                    else:
                        metrics = own
                found.append((r.seed, metrics))
        by_seed: dict[str, dict[int, float]] = {}
        for seed, metrics in found:
            for k, v in metrics.items():
                by_seed.setdefault(k, {})[seed] = float(v)
        values = {k: list(v.values()) for k, v in by_seed.items()}
        for k in values:
            if k not in metric_names and k.rpartition("/")[2] in HEADLINE:
                metric_names.append(k)
        rows.append({
            "schedule": spec.schedule, "pipeline": spec.name, "model": spec.model_label,
            "seeds": sorted(seed for seed, _ in found), "values": values, "by_seed": by_seed,
            "other_variant": other,
        })  # fmt: skip
    return rows, sorted(metric_names, key=_headline_order)


def _seeds_run(ws: Workspace, spec) -> list[int]:
    """The seeds any variant of the pipeline ran with here (its file's own when none did)."""
    seeds = sorted({r.seed for r in ws.pipeline_records(spec.name)}) if ws.exists else []
    return seeds or [spec.seed]


def _runs(ws: Workspace, specs) -> list[tuple[int, dict[str, float]]]:
    """(seed, final metrics) of each spec whose evaluations are done here under its own stage keys. A pipeline
    record holds only a seed's last run, so a variant run before another is read from its evaluate stages'
    records (without compute figures: those belong to a pipeline run)."""
    out = []
    if not ws.exists:
        return out
    for spec in specs:
        keys = _keys(spec)
        record = ws.pipeline_record(spec.name, spec.seed)
        if record is not None and record.finished and _same_run(record, keys):
            out.append((spec.seed, record.metrics or {}))
            continue
        metrics = _from_stages(ws, spec, keys)
        if metrics is not None:
            out.append((spec.seed, metrics))
    return out


def _from_stages(ws: Workspace, spec, keys: dict[str, str | None]) -> dict[str, float] | None:
    """The final metrics of `spec` from its evaluate stages' records under `keys`, None unless all are done."""
    from .records import PipelineRecord, StageEntry, StageState
    from .runner import final_metrics

    evals = [n for n, st in spec.stages.items() if st.kind == "evaluate"]
    done = {n: _stage_record(ws, keys[n]) for n in evals if keys[n] is not None}
    if not evals or any(done.get(n) is None for n in evals):
        return None
    entries = {n: StageEntry(key=keys[n], state=StageState.DONE, metrics=done[n].metrics) for n in evals}
    metrics = final_metrics(spec, PipelineRecord(stages=entries))
    return {k: v for k, v in metrics.items() if k not in ("compute_s", "saved_by_reuse_s")}


def _keys(spec) -> dict[str, str | None]:
    from . import __version__
    from .data import Datasets
    from .graph import stage_keys

    return stage_keys(spec, Datasets(None).identity_or_none, __version__)


def _same_run(record, keys: dict[str, str | None]) -> bool:
    """The record ran these stage keys (a key unknown here, real data absent, cannot tell: trusted)."""
    return record.keys.keys() == keys.keys() and all(k is None or record.keys[n] == k for n, k in keys.items())


def _stage_record(ws: Workspace, key: str):
    try:
        return ws.stage(key).record()
    except ValueError:  # damaged: as good as not done (the next run redoes it)
        return None


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else None


def _cell(values: list[float], digits: int = 3) -> str:
    mean, std = _mean_std(values)
    if mean is None:
        return "-"
    return f"{mean:.{digits}f}" + (f" ± {std:.{digits}f}" if std is not None else "")


def paired_differences(row: dict, base: dict, metric: str) -> list[float]:
    """row - base for `metric`, seed by seed, over the seeds both have: the seed's share of the spread cancels."""
    mine, theirs = row["by_seed"].get(metric, {}), base["by_seed"].get(metric, {})
    return [mine[s] - theirs[s] for s in sorted(mine.keys() & theirs.keys())]


def compare_table(pipelines, workspace, metrics, fmt: str, baseline: str | None = None, overrides=(), seeds=()) -> str:
    """The comparison in `fmt`; with `baseline` (a pipeline file among `pipelines`, or its name), a column of
    each row's paired difference from it in the first metric; with `overrides`/`seeds`, that variant's runs."""
    rows, names = rows_for(pipelines, workspace, overrides, seeds)
    names = list(metrics) or names
    base = None
    if baseline is not None:
        from .spec import load_pipeline

        wanted = load_pipeline(baseline).name if baseline.endswith((".yaml", ".yml")) else baseline
        base = next((r for r in rows if r["pipeline"] == wanted), None)
        if base is None:
            raise ValueError(f"--baseline {baseline}: not among the compared pipelines; list its file too")
    delta = f"Δ {names[0]} vs {base['pipeline']}" if base is not None and names else None
    if fmt == "json":
        out = []
        for r in rows:
            entry = {"schedule": r["schedule"], "pipeline": r["pipeline"], "model": r["model"], "seeds": r["seeds"],
                     "other_variant": r["other_variant"]}  # fmt: skip
            for k in [*names, "compute_s", "saved_by_reuse_s"]:
                mean, std = _mean_std(r["values"].get(k, []))
                seeds = r["by_seed"].get(k, {})  # each seed's value, for a user's own statistics
                entry[k] = {
                    "mean": mean,
                    "std": std,
                    "n": len(seeds),
                    "by_seed": {str(s): seeds[s] for s in sorted(seeds)},
                }
            if delta:
                diffs = paired_differences(r, base, names[0])
                mean, std = _mean_std(diffs)
                entry["delta"] = {"metric": names[0], "baseline": base["pipeline"], "mean": mean, "std": std,
                                  "n": len(diffs)}  # fmt: skip
            out.append(entry)
        return json.dumps(out, indent=2)
    header = ["schedule", "pipeline", "model", "seeds", *names, *([delta] if delta else []), "compute s",
              "saved by reuse s"]  # fmt: skip
    body = []
    for r in rows:
        cells = [r["schedule"], r["pipeline"], r["model"], str(len(r["seeds"]))]
        cells += [_cell(r["values"].get(k, [])) for k in names]
        if delta:
            cells.append("baseline" if r is base else _cell(paired_differences(r, base, names[0])))
        cells += [_cell(r["values"].get("compute_s", []), 1), _cell(r["values"].get("saved_by_reuse_s", []), 1)]
        body.append(cells)
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(header)
        w.writerows(body)
        return buf.getvalue().rstrip("\n")
    footer = totals_line(rows)
    missing = [r["pipeline"] for r in rows if not r["seeds"]]
    note = f"\n(no finished run yet for: {', '.join(missing)})" if missing else ""
    for r in rows:
        if r["other_variant"]:
            seeds = ", ".join(map(str, r["other_variant"]))
            note += (f"\n({r['pipeline']}: the runs of seed {seeds} are of another variant of the file, run with"
                     " --set or before an edit: give compare the same --set to pick a variant)")  # fmt: skip
    if fmt == "markdown":  # pasted into a report, the note must travel with the table
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(c) + " |" for c in body]
        return "\n".join(lines) + f"\n\n{footer}" + note
    return table([header, *body]) + f"\n{footer}" + note


def totals_line(rows: list[dict]) -> str:
    """Compute over every pipeline run shown. Each stage's time is counted once, in the run that computed it;
    the saving is what the reusing runs would have spent computing those stages again."""
    runs = sum(len(r["seeds"]) for r in rows)
    spent = sum(sum(r["values"].get("compute_s", [])) for r in rows)
    saved = sum(sum(r["values"].get("saved_by_reuse_s", [])) for r in rows)
    share = f" ({100 * saved / (spent + saved):.0f} % of running each alone)" if spent + saved > 0 else ""
    plural = "" if runs == 1 else "s"
    return f"in all: {runs} pipeline run{plural}, compute spent {spent:.1f} s, saved by reuse {saved:.1f} s{share}"
