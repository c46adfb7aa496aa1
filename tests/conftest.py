"""Shared test set-up.

bpy is imported first: pymeshlab loaded before bpy breaks bpy (both ship an
Embree library), and cv2/PIL must come before pycolmap (platform-notes).
"""

import os

import bpy  # noqa: F401  (import order matters, see above)
import cv2  # noqa: F401
import pytest


def pytest_collection_modifyitems(config, items):
    if os.environ.get("SCANT_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow benchmark-sized run; set SCANT_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
