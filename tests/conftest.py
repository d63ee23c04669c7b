"""Shared fixtures: small synthetic worlds, generated once per test session."""

import pytest

from esnet.data.synthetic import generate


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
