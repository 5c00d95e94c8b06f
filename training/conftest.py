"""Puts training/ on sys.path so tests import ``upose3d_train`` without installing it."""

import sys
from pathlib import Path

TRAINING_DIR = Path(__file__).resolve().parent
if str(TRAINING_DIR) not in sys.path:
    sys.path.insert(0, str(TRAINING_DIR))
