"""Shared fixtures.

``tiny_sdxl_dir``: a tiny random-weight SDXL model in diffusers layout, built once per test
session (about a second; see :func:`geostyle_lab.guidance.tiny.build_tiny_sdxl`), so that the real
SDXL loading, LoRA and SDS code runs offline.

``one_torch_thread``: module-scoped, for modules that mark themselves with
``pytestmark = pytest.mark.usefixtures("one_torch_thread")``: tiny models gain nothing from
intra-op threads, which cost several times more on a busy CPU.
"""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session")
def tiny_sdxl_dir(tmp_path_factory):
    from geostyle_lab.guidance.tiny import build_tiny_sdxl

    return build_tiny_sdxl(tmp_path_factory.mktemp("tiny_sdxl") / "model")


@pytest.fixture(scope="module")
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
