"""The quality bar of the offline pipeline, as a statistic over seeds (issue: clean stylization).

A ``cpu``-preset run of the open tube toward references of a 1.6x longer tube
(geostyle_lab/quality.py ``tube_longer``, the benchmark's smallest pair), over 3 seeds, once
with 1 torch thread and once with 2,
so that a different float rounding gives other trajectories. What is asserted holds for the
median over seeds with a margin (Chamfer to the target), or for every run (no inverted face,
no crumpling, same faces): not one pinned trajectory. The full bar (every pair, 5 seeds, the
whole preset) is the quality benchmark's, benchmarks/bench_quality.py; see BENCHMARKS.md.
"""

from __future__ import annotations

import statistics

import pytest
import torch

from geostyle_lab.config import preset
from geostyle_lab.quality import run_pair

SEEDS = (0, 1, 2)
#: The preset's schedule and every option, at 64² renders and references (a quarter of the
#: pixels; the benchmark checks the preset's own 128²) to keep the suite's time.
CHEAPER = {"resolution": 64, "reference_resolution": 64}


@pytest.mark.slow
@pytest.mark.parametrize("threads", [1, 2])
def test_cpu_preset_lengthens_the_tube_over_seeds(threads):
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        runs = [run_pair("tube_longer", preset("cpu").override(CHEAPER | {"seed": s}))[1] for s in SEEDS]
    finally:
        torch.set_num_threads(before)
    ratios = [r["chamfer_ratio"] for r in runs]
    # the bar (median <= 0.4, every run <= 0.6); measured 0.07 on 2026-12-25 (the preset's
    # 0.15 px edges; BENCHMARKS.md, Quality)
    assert statistics.median(ratios) <= 0.4, ratios
    assert max(ratios) <= 0.6, ratios
    for r in runs:
        assert r["inverted_faces"] == 0, r
        assert r["roughness_ratio"] <= 1.15, r
        assert r["finite"] and r["faces_identical"], r
    assert statistics.median(r["iou_result"] for r in runs) > runs[0]["iou_source"] + 0.05


def _bench_quality():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_quality.py"
    spec = importlib.util.spec_from_file_location("bench_quality", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gallery_affine_tile_is_the_best_affine_map():
    """The benchmark gallery's affine-ceiling tile draws quality.affine_fit: for the tube, one part,
    whose target is a stretch (an affine map), it is the target's own picture; a pair whose target
    does not correspond vertex for vertex gets no tile."""
    import numpy as np

    from geostyle_lab.quality import load_pair

    bq = _bench_quality()
    pair = load_pair("tube_longer")
    tile = bq.affine_tile("tube_longer", np.zeros(len(pair.source.faces), np.int64), 0.0)
    target = bq._images(pair.target.vertices, pair.target.faces)
    source = bq._images(pair.source.vertices, pair.source.faces)
    assert tile.shape == target.shape
    below_label = (slice(16, None), slice(None))
    err = np.abs(tile[below_label].astype(float) - target[below_label]).mean()
    assert err < 0.1 * np.abs(source[below_label].astype(float) - target[below_label]).mean(), err
    legs = load_pair("legs_longer")
    assert bq.affine_tile("legs_longer", np.zeros(len(legs.source.faces), np.int64), None) is None
