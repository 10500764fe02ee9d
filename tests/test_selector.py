"""The hemisphere selector spreads the chosen views over the hemisphere; fallbacks never crash."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex.capture import open_capture
from difftex.geometry import angle_deg, camera_direction, quaternion_to_rotation
from difftex.plugins.select.selector import (
    AllFramesSelector,
    HemisphereSelector,
    evenly_spaced,
    hemisphere_directions,
    rotation_to_axis,
    select_by_direction,
)
from difftex.stage import StageContext


def quaternion_for_direction(d, roll_deg: float = 0.0) -> list[float]:
    """A device -> world quaternion whose camera direction R @ [0,0,1] is ``d``, turned by
    ``roll_deg`` about the device's own z axis first (roll must not change the direction)."""
    d = np.asarray(d, float) / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    angle = math.atan2(np.linalg.norm(axis), float(np.dot(z, d)))
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-12 else np.array([1.0, 0, 0])
    q_dir = np.r_[math.cos(angle / 2), math.sin(angle / 2) * axis]
    r = math.radians(roll_deg)
    q_roll = np.array([math.cos(r / 2), 0.0, 0.0, math.sin(r / 2)])
    w1, x1, y1, z1 = q_dir
    w2, x2, y2, z2 = q_roll
    return [
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ]


def direction(polar_deg: float, azimuth_deg: float) -> np.ndarray:
    t, p = math.radians(polar_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def write_capture(root: Path, orientations: list, reference: int = 0, truncate: tuple = ()) -> Path:
    """A capture of tiny noise frames with the given orientations (None: no orientation)."""
    (root / "frames").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    frames = []
    for k, q in enumerate(orientations):
        name = f"frames/{k:04d}.png"
        cv2.imwrite(str(root / name), rng.integers(0, 256, (6, 8, 3), dtype=np.uint8))
        if k in truncate:
            data = (root / name).read_bytes()
            (root / name).write_bytes(data[:20])
        entry = {"image": name}
        if q is not None:
            entry["orientation"] = [float(v) for v in q]
        frames.append(entry)
    doc = {"difftex_capture": 1, "reference": reference, "frames": frames}
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


def select(capture, cls=HemisphereSelector, **params):
    ctx = StageContext(stage_id="select", params=cls.defaults() | params, seed=0)
    return cls().run(ctx, capture=capture)["selection"], ctx


def test_camera_direction_follows_the_android_convention():
    assert np.allclose(camera_direction([1, 0, 0, 0]), [0, 0, 1])  # flat, screen up
    s = math.sqrt(0.5)
    assert np.allclose(camera_direction([s, s, 0, 0]), [0, -1, 0])  # 90 deg about world x
    R = quaternion_to_rotation(quaternion_for_direction(direction(40, 70), roll_deg=33))
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert angle_deg(R @ [0, 0, 1], direction(40, 70)) < 1e-6


@pytest.mark.parametrize("method", ["fibonacci", "stratified"])
def test_target_directions_are_uniform_over_the_upper_hemisphere(method):
    d = hemisphere_directions(2000, method, np.random.default_rng(3))
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0) and d[:, 2].min() > 0
    # uniform by solid angle <=> z uniform on [0, 1]
    assert abs(d[:, 2].mean() - 0.5) < 0.01
    assert abs((d[:, 2] > math.cos(math.radians(60))).mean() - 0.5) < 0.02
    assert abs(d[:, 0].mean()) < 0.05 and abs(d[:, 1].mean()) < 0.05


def test_frames_at_the_target_directions_are_chosen_over_near_misses(tmp_path):
    targets = hemisphere_directions(8)
    rng = np.random.default_rng(5)
    exact = [quaternion_for_direction(t, roll_deg=rng.uniform(0, 360)) for t in targets]
    decoys = []
    for t in targets:  # 15 degrees off each target, in a random direction
        perp = np.cross(t, rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        d = math.cos(math.radians(15)) * t + math.sin(math.radians(15)) * perp
        decoys.append(quaternion_for_direction(d))
    order = rng.permutation(16)
    orientations = [(exact + decoys)[k] for k in order]
    exact_positions = {int(np.nonzero(order == k)[0][0]) for k in range(8)}
    reference = int(np.nonzero(order == 3)[0][0])
    capture = open_capture(write_capture(tmp_path, orientations, reference=reference))
    selection, ctx = select(capture, count=8)
    assert set(selection.indices) == exact_positions
    assert reference in selection.indices
    assert selection.indices == sorted(selection.indices)
    assert selection.info["fallback"] is None
    assert selection.info["order"][0] == reference


def test_rare_oblique_views_win_over_many_near_duplicates(tmp_path):
    zenith = [quaternion_for_direction(direction(3 * (k % 2), 36 * k)) for k in range(20)]
    oblique = [quaternion_for_direction(direction(60, az)) for az in (0, 120, 240)]
    capture = open_capture(write_capture(tmp_path, zenith + oblique, reference=4))
    selection, ctx = select(capture, count=4)
    assert selection.indices == [4, 20, 21, 22]
    spread = selection.info["spread"]
    assert spread["polar_max_deg"] == pytest.approx(60.0, abs=0.01)
    assert spread["max_pairwise_deg"] == pytest.approx(
        angle_deg(direction(60, 0), direction(60, 120)), abs=0.01
    )
    assert ctx.record["selected"] == [4, 20, 21, 22]
    json.dumps(selection.to_state()[0])
    json.dumps(ctx.record)


def test_greedy_reference_function_takes_each_frame_once():
    dirs = {i: direction(10 * i, 0) for i in range(5)}
    picks = select_by_direction(dirs, np.array([direction(0, 0)] * 4), count=4, reference=2)
    assert picks == [2, 0, 1, 3]  # reference first, then nearest free frames to the zenith


def test_without_orientation_frames_are_evenly_spaced_in_capture_order(tmp_path):
    capture = open_capture(write_capture(tmp_path, [None] * 10, reference=5))
    selection, _ = select(capture, count=4)
    assert 5 in selection.indices and len(selection.indices) == 4
    assert selection.indices == [0, 4, 5, 9]
    assert "evenly spaced" in selection.info["fallback"]
    assert evenly_spaced(list(range(10)), 4) == [0, 3, 6, 9]


def test_mixed_orientations_fill_up_with_unoriented_frames(tmp_path):
    oriented = [quaternion_for_direction(direction(20 * k, 50 * k)) for k in range(4)]
    capture = open_capture(write_capture(tmp_path, oriented + [None] * 6, reference=0))
    selection, _ = select(capture, count=6)
    assert selection.indices == [0, 1, 2, 3, 4, 9]
    assert "2 frames without orientation added" in selection.info["fallback"]
    capture = open_capture(write_capture(tmp_path / "b", [None] + oriented, reference=0))
    selection, _ = select(capture, count=3)
    assert 0 in selection.indices and len(selection.indices) == 3


def test_unusable_frames_are_never_selected(tmp_path):
    orientations = [quaternion_for_direction(direction(7 * k, 40 * k)) for k in range(6)]
    capture = open_capture(write_capture(tmp_path, orientations, truncate=(2, 4)))
    assert set(capture.unusable) == {2, 4}
    selection, _ = select(capture, count=30)
    assert selection.indices == [0, 1, 3, 5]
    everything, ctx = select(capture, cls=AllFramesSelector)
    assert everything.indices == [0, 1, 3, 5]
    assert set(ctx.record["skipped_unusable"]) == {"2", "4"}


def test_reference_axis_rotates_the_hemisphere_to_the_reference_view(tmp_path):
    R = rotation_to_axis(direction(90, 0))
    assert np.allclose(R @ [0, 0, 1], direction(90, 0))
    # a sample on a wall: cameras look at it horizontally, around world +x
    dirs = [direction(90, 0)] + [
        direction(90 - 40 * math.cos(a), 40 * math.sin(a))
        for a in np.linspace(0, 2 * math.pi, 9)[:-1]
    ]
    capture = open_capture(write_capture(tmp_path, [quaternion_for_direction(d) for d in dirs]))
    selection, _ = select(capture, count=5, axis="reference")
    assert selection.info["axis"] == pytest.approx([1.0, 0.0, 0.0], abs=1e-4)
    assert 0 in selection.indices and len(selection.indices) == 5
