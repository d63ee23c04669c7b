"""Pipeline datasets: their identities (for stage keys) and the datasets themselves, real or synthetic."""

from __future__ import annotations

from pathlib import Path

from .graph import synthetic_identity
from .spec import DatasetSpec
from .store import Workspace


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

            synth(ds.kind, target, pairs=syn.pairs, seed=syn.seed, size=syn.size, test_pairs=syn.test_pairs)

        return self.workspace.ensure_synthetic(synthetic_identity(ds), generate)

    def build(self, ds: DatasetSpec, split: str | None):
        split = ds.split(split)
        key = (ds.name, ds.kind, str(ds.root), ds.synthetic, split, tuple(sorted(ds.options.items())))
        if key not in self._cache:
            from esnet.data import build_dataset

            self._cache[key] = build_dataset(ds.kind, self.root(ds), split, **ds.build_kwargs())
        return self._cache[key]
