"""``estimator.roughness`` (issue 17 item 5): a rough roughness estimate from the highlight's
spread across views (plugins/estimate/roughness.py, pipelines/material.yaml).

The reference function on views with known answers, the stage's parameter bounds, and two
simulated studio captures differing only in the sample's specular roughness (0.05 vs 0.4):
the rougher one must read clearly rougher, in roughness.png and in material.gltf.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from difftex import api
from difftex.plugins.estimate.roughness import (
    MIN_NCC,
    RoughnessConfig,
    RoughnessEstimator,
    roughness_maps,
)

ROOT = Path(__file__).resolve().parents[1]
MATERIAL = ROOT / "pipelines" / "material.yaml"
CONFIG = RoughnessConfig(min_ncc=MIN_NCC, highlight=0.1, floor=0.02, fill_rough=0.5)


def views(excesses, diffuse=0.2, size=(3, 2)):
    """(warped, valid) pairs of a uniform ``diffuse`` grey plus each view's excess (linear)."""
    w, h = size
    return [(np.full((h, w, 3), diffuse + e, np.float32), np.ones((h, w), bool)) for e in excesses]


def test_fill_factor_of_known_views():
    diffuse = np.full((2, 3, 3), 0.2, np.float32)
    # one view of five holds the highlight: fill = (0.5 / 5) / 0.5 = 0.2, roughness 0.2 / 0.5
    glossy = roughness_maps(views([0, 0.5, 0, 0, 0]), diffuse, "linear", CONFIG)
    assert np.allclose(glossy["fill"], 0.2, atol=1e-6)
    assert np.allclose(glossy["roughness"], 0.4, atol=1e-6)
    assert np.allclose(glossy["peak"], 0.5 / 0.22, atol=1e-5)
    assert glossy["views"].min() == 5 and glossy["seen"].all()
    # the same sheen in every view but the darkest: fill 0.8 -> fully rough (clipped to 1)
    rough = roughness_maps(views([0, 0.1, 0.1, 0.1, 0.1]), diffuse, "linear", CONFIG)
    assert np.allclose(rough["fill"], 0.8, atol=1e-6) and np.allclose(rough["roughness"], 1.0)
    # a strength-free statistic: ten times the highlight, same value
    strong = roughness_maps(
        views([0, 5.0, 0, 0, 0], diffuse=0.02),
        np.full((2, 3, 3), 0.02, np.float32),
        "linear",
        CONFIG,
    )
    assert np.allclose(strong["fill"], 0.2, atol=1e-6)
    # no view above highlight x (d + floor) = 0.022: matte default 1, not seen
    matte = roughness_maps(views([0, 0.01, 0.005]), diffuse, "linear", CONFIG)
    assert not matte["seen"].any() and np.all(matte["roughness"] == 1.0)


def test_invalid_views_do_not_count_and_srgb_is_linearised():
    diffuse = np.full((1, 2, 3), 0.2, np.float32)
    frames = views([0, 0.5, 0.5], size=(2, 1))
    frames[2] = (frames[2][0], np.array([[True, False]]))  # third view misses pixel 1
    maps = roughness_maps(frames, diffuse, "linear", CONFIG)
    assert maps["views"].tolist() == [[3, 2]]
    assert np.allclose(maps["fill"], [[2 / 3, 1 / 2]], atol=1e-6)
    # sRGB: the excess is taken in linear light (0.5 encoded is 0.214 linear, 0.2 is 0.0331)
    srgb = roughness_maps(views([0, 0.3]), np.full((2, 3, 3), 0.2, np.float32), "srgb", CONFIG)
    assert np.allclose(srgb["peak"], (0.21404 - 0.03310) / (0.03310 + 0.02), atol=1e-3)


def test_params_are_bounded():
    for p in RoughnessEstimator.params:
        assert p.minimum is not None and p.maximum is not None, p.name
        assert p.default is None or p.minimum <= p.default <= p.maximum, p.name
    assert RoughnessEstimator.products == {"roughness": "roughness.png"}


def run_material(capture, out) -> tuple[float, np.ndarray, float]:
    """(record's roughness_factor, roughness.png in 0..1, material.gltf's roughnessFactor)."""
    report = api.run(MATERIAL, capture, out, use_cache=False, report=False)
    record = next(s for s in report["stages"] if s.get("id") == "roughness")["record"]
    picture = cv2.imread(str(Path(out) / "roughness.png"), cv2.IMREAD_UNCHANGED)
    assert picture is not None and picture.dtype == np.uint8
    gltf = json.loads((Path(out) / "material.gltf").read_text())
    factor = gltf["materials"][0]["pbrMetallicRoughness"]["roughnessFactor"]
    return record["roughness_factor"], picture.astype(np.float32) / 255.0, factor


def test_rougher_sample_reads_rougher(sim_capture_factory, tmp_path):
    """Studio, 12 views + reference at 320 x 240: measured 0.538 (roughness 0.05) and 0.758
    (0.4); the margin asked is half that gap."""
    estimates = {}
    for roughness in (0.05, 0.4):
        capture = sim_capture_factory("studio", sets={"material.specular.roughness": roughness})
        factor, picture, gltf_factor = run_material(capture, tmp_path / f"r{roughness}")
        assert 0.0 <= picture.min() and picture.max() <= 1.0
        assert 0.0 <= factor <= 1.0 and math.isclose(gltf_factor, factor, abs_tol=1e-4)
        # the scalar is the median of the map (roughness.png quantised to 8 bits)
        assert abs(float(np.median(picture[..., 0])) - factor) <= 2 / 255
        estimates[roughness] = factor
    assert estimates[0.05] == pytest.approx(0.538, abs=0.08)
    assert estimates[0.4] == pytest.approx(0.758, abs=0.08)
    assert estimates[0.4] - estimates[0.05] >= 0.11
