"""Shared fixtures: the tiny BVH fixture and a seeded random generator."""

from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).resolve().parent / "fixtures"


@pytest.fixture
def tiny_bvh_path() -> Path:
    return FIXTURES / "tiny.bvh"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
