"""Helpers shared by the test modules (importable: pytest puts tests/ on sys.path)."""

import pytest

from upose3d_train import paths


def mocap_available() -> bool:
    return paths.mocap_dir().is_dir()


#: Skip a test when ../shared/data/mocap (relative to the repository) is absent, as in CI.
requires_mocap = pytest.mark.skipif(not mocap_available(), reason="shared mocap data (../shared/data/mocap) not present")
