"""Pipeline datasets: their identities (for stage keys) and the datasets themselves, real or synthetic."""

from __future__ import annotations

from pathlib import Path

from .graph import synthetic_identity
from .spec import DatasetSpec
from .store import Workspace, read_json, write_json


class Datasets:
    """Resolves a pipeline's DatasetSpecs. Real roots are read where they are; synthetic worlds are generated
    into the workspace on first use. Built datasets are cached per (name, split)."""

    def __init__(self, workspace: Workspace | None) -> None:
        self.workspace = workspace
        self._cache: dict[tuple, object] = {}

    def identity(self, ds: DatasetSpec, split: str | None) -> str:
        """Synthetic: from the parameters alone. Real: the dataset's fingerprint (stat only); DataError if the
        root is missing or holds no pairs."""
        if ds.synthetic is not None:
            return synthetic_identity(ds)
        return self.build(ds, split).identity()

    def identity_or_none(self, ds: DatasetSpec, split: str | None) -> str | None:
        """For `plan`: None where real data is absent (the key is then unknown)."""
        from esnet.data import DataError

        try:
            return self.identity(ds, split)
        except DataError:
            return None

    def root(self, ds: DatasetSpec) -> Path:
        if ds.synthetic is None:
            return ds.root
        if self.workspace is None:
            raise RuntimeError("a synthetic dataset needs a workspace to be generated into")
        syn = ds.synthetic

        def generate(target: Path) -> None:
            from esnet.data.synthetic import generate as synth

            synth(ds.kind, target, pairs=syn.pairs, seed=syn.seed, size=syn.size, test_pairs=syn.test_pairs,
                  progress=True)  # fmt: skip

        return self.workspace.ensure_synthetic(synthetic_identity(ds), generate)

    def build(self, ds: DatasetSpec, split: str | None):
        split = ds.split(split)
        key = (ds.name, ds.kind, str(ds.root), ds.synthetic, split, tuple(sorted(ds.options.items())))
        if key not in self._cache:
            from esnet.data import build_dataset

            self._cache[key] = build_dataset(ds.kind, self.root(ds), split, **ds.build_kwargs())
        return self._cache[key]


def require_ground_truth(spec, datasets: Datasets) -> None:
    """Before anything runs: a stage that scores against ground truth (`data` of train, finetune and evaluate;
    any `val`) on a real dataset that has none (e.g. a `pairs` folder without disparity/) is a SpecError at that
    stage. Splits known to lack it (kitti2015 test) are refused by the spec already; synthetic worlds have it."""
    from stages.traits import NEEDS_GROUND_TRUTH

    from .spec import SpecError

    for st in spec.stages.values():
        for field_name in ("data", "val"):
            ref = getattr(st.config, field_name, None)
            if ref is None or not (field_name == "val" or st.kind in NEEDS_GROUND_TRUTH):
                continue
            ds = spec.datasets[ref.dataset]
            if ds.synthetic is not None:
                continue
            dataset = datasets.build(ds, ref.split)
            if not dataset.has_ground_truth:
                article = "an" if st.kind[0] in "aeiou" else "a"
                why = f"{article} {st.kind} stage needs it"
                if field_name == "val":
                    why = "validation reports errors against it"
                raise SpecError(
                    st.at,
                    f"stage '{st.name}' field '{field_name}': {ds.kind} dataset '{ds.name}' at {ds.root} has no "
                    f"ground truth (no disparity files), and {why} (add them: {dataset.layout})",
                )


def scan(dataset, workers: int | None = None, desc: str | None = None) -> tuple[list[str], list[dict]]:
    """Load every sample of `dataset` in this process (threads: the decoders release the GIL), with no manifest.
    Returns the one-line DataError of each bad sample, in index order, and per good sample its disparity range and
    valid-pixel density. `orchestrator.datacheck.check` is the parallel, incremental check."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    from esnet.progress import Progress

    from .datacheck import verdict

    results = []
    with (
        ThreadPoolExecutor(workers or min(8, os.cpu_count() or 1)) as pool,
        Progress(len(dataset), desc or f"reading {getattr(dataset, 'name', 'data')}", unit="pair") as bar,
    ):
        for r in pool.map(lambda i: verdict(dataset, i), range(len(dataset))):
            results.append(r)
            bar.update()
    return [r for r in results if isinstance(r, str)], [r for r in results if isinstance(r, dict)]


def check_real_data(specs, workspace: Workspace, out=None) -> list[tuple[Path, dict]]:
    """Before a run creates anything: load every sample of every real dataset split the pipelines read.

    A bad sample raises DataError (one line: the first bad file and its problem) unless every stage that reads
    that split skips bad samples (`on_bad_sample: skip`), which only warns. Validation and evaluation never skip.
    A split whose fingerprint (Datasets.identity) was checked before in this workspace is not loaded again; any
    other is checked by orchestrator.datacheck.check: in worker processes, and reading only the samples whose files
    changed since a check from any workspace (the user-level manifest).
    Returns the (cache path, result) pairs to record once the workspace exists (`record_checks`).
    """
    from .console import warn

    policies: dict[tuple, list[str]] = {}
    specs_of: dict[tuple, tuple] = {}
    for spec in specs:
        for st in spec.stages.values():
            refs = st.data_refs()
            for ref in refs:
                ds = spec.datasets[ref.dataset]
                if ds.synthetic is not None:
                    continue  # generated by us, from its parameters
                policy = getattr(st.config, "on_bad_sample", "error") if ref is refs[0] and st.trains else "error"
                where = (ds.kind, str(ds.root), ds.split(ref.split), tuple(sorted(ds.options.items())))
                policies.setdefault(where, []).append(policy)
                specs_of[where] = (ds, ref.split)
    datasets = Datasets(None)
    todo = []
    for where, (ds, split) in specs_of.items():
        dataset = datasets.build(ds, split)
        cache = workspace.root / "data" / "checked" / f"{ds.kind}-{dataset.identity()}.json"
        try:
            result = read_json(cache)
        except ValueError:
            result = None
        if result is None:
            from .datacheck import Source, check

            # A large one takes a while: `out` hears what is read (and why nothing else happens) and the summary.
            source = Source.of(ds.kind, ds.root, where[2], ds.build_kwargs())
            result = {"pairs": len(dataset), "bad": check(source, dataset=dataset, out=out).bad}
            todo.append((cache, result))
        bad = result["bad"]
        if not bad:
            continue
        more = f" (and {len(bad) - 1} more bad samples; `orchestrate data check {ds.kind} {ds.root}` lists them)"
        first = bad[0] + (more if len(bad) > 1 else "")
        if "error" in policies[where]:
            from esnet.data import DataError  # here only: a run on synthetic data alone never imports torch

            raise DataError(first)
        warn(f"{ds.kind} {where[2]} at {ds.root}: {len(bad)} bad sample(s), skipped (on_bad_sample: skip): {first}")
    return todo


def record_checks(todo: list[tuple[Path, dict]]) -> None:
    for path, result in todo:
        write_json(path, result)
