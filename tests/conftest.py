"""Shared fixtures: small synthetic worlds and a migrated MLflow store, made once per test session."""

import pytest

from esnet.data.synthetic import generate


@pytest.fixture(autouse=True)
def esnet_cache(tmp_path_factory, monkeypatch):
    """Data-check manifests (orchestrator.datacheck) go to a folder of each test's own, never to ~/.cache."""
    path = tmp_path_factory.mktemp("esnet-cache")
    monkeypatch.setenv("ESNET_CACHE_DIR", str(path))
    return path


@pytest.fixture(scope="session")
def sf_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sf")
    generate("sceneflow", root, pairs=12, seed=0, size=(256, 128), test_pairs=2)
    return root


@pytest.fixture(scope="session")
def kitti_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    generate("kitti2015", root, pairs=8, seed=1, size=(320, 96), test_pairs=2)
    return root


@pytest.fixture(scope="session")
def kitti_small(tmp_path_factory):
    """Four synthetic KITTI pairs at 256x128 (one in the authors' validation split)."""
    root = tmp_path_factory.mktemp("k")
    generate("kitti2015", root, pairs=4, seed=5, size=(256, 128), test_pairs=1)
    return root


@pytest.fixture(scope="session")
def store(tmp_path_factory):
    """A migrated MLflow store to start training workspaces from (migrating one takes ~5 s)."""
    from orchestrator.tracking import ensure_store

    ws = tmp_path_factory.mktemp("store")
    ensure_store(ws, "sqlite:///" + str(ws / "mlflow.db"))
    return ws / "mlflow.db"


@pytest.fixture
def one_thread():
    """Training in this process: one thread is several times faster on a busy 2-core machine."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
