"""Shared pytest set-up: tests marked ``cuda`` run only where Warp sees a CUDA device."""
from __future__ import annotations

import pytest


def _cuda_available() -> bool:
    try:
        import warp as wp

        wp.init()
        return bool(wp.is_cuda_available())
    except Exception:       # no driver, no warp: no CUDA tests
        return False


def pytest_collection_modifyitems(config, items):
    marked = [it for it in items if it.get_closest_marker("cuda") is not None]
    if not marked or _cuda_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device (Warp finds none)")
    for it in marked:
        it.add_marker(skip)
