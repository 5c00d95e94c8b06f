"""Filesystem locations used by the toolkit, all resolved relative to the repository.

Owns: the repository root, the shared data folder (``../shared`` next to the repository,
overridable with ``UPOSE3D_SHARED``), the mocap folder and the h36m-dev file inside it, and the git-ignored
cache folder (``training/.cache``, overridable with ``UPOSE3D_CACHE``). Nothing here
hard-codes an absolute path.
"""

from __future__ import annotations

import os
from pathlib import Path

SHARED_ENV = "UPOSE3D_SHARED"
CACHE_ENV = "UPOSE3D_CACHE"

PACKAGE_DIR = Path(__file__).resolve().parent
TRAINING_DIR = PACKAGE_DIR.parent
REPO_ROOT = TRAINING_DIR.parent


def shared_dir() -> Path:
    """The shared folder: ``$UPOSE3D_SHARED`` or ``<repo>/../shared``."""
    override = os.environ.get(SHARED_ENV)
    return Path(override) if override else REPO_ROOT.parent / "shared"


def mocap_dir() -> Path:
    """Folder holding one sub-folder of BVH files per mocap source."""
    return shared_dir() / "data" / "mocap"


def h36m_dev_file() -> Path:
    """The h36m-dev evaluation file (real 2D detections with GT 3D; never copied here)."""
    return shared_dir() / "data" / "h36m-dev" / "h36m_dev_s1-s8.npz"


def cache_dir() -> Path:
    """Git-ignored cache folder (created on demand by the callers that write to it)."""
    override = os.environ.get(CACHE_ENV)
    return Path(override) if override else TRAINING_DIR / ".cache"


def fixtures_dir() -> Path:
    """The repository's shared test fixtures (read by the Rust tests too)."""
    return REPO_ROOT / "tests" / "fixtures"
