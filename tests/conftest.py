"""Shared fixtures.

``tiny_sdxl_dir``: a tiny random-weight SDXL model in diffusers layout, built once per test
session (about a second; see :func:`geostyle_lab.guidance.tiny.build_tiny_sdxl`), so that the real
SDXL loading, LoRA and SDS code runs offline.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_sdxl_dir(tmp_path_factory):
    from geostyle_lab.guidance.tiny import build_tiny_sdxl

    return build_tiny_sdxl(tmp_path_factory.mktemp("tiny_sdxl") / "model")
