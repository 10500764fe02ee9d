"""compositor.min_opencl against the reference compositor.min: a smooth texture seen through
known homographies, each frame with a highlight at a different place."""

from __future__ import annotations

import tracemalloc

import cv2
import numpy as np
import pytest
import yaml

from difftex import opencl
from difftex.artifacts import Alignment, Scores
from difftex.capture import open_capture
from difftex.errors import StageError
from difftex.geometry import warp_to_reference
from difftex.plugins.composite.minimum import MinCompositor, composite_min, min_over_frames
from difftex.plugins.composite.minimum_opencl import (
    FusedMinimum,
    MinOpenclCompositor,
    min_over_frames_opencl,
)
from difftex.stage import StageContext

cl = pytest.importorskip("pyopencl")
W, H = 160, 120
LEVEL = 1 / 255

HOMOGRAPHIES = [  # frame -> reference: shifts, rotations, scale, perspective
    np.eye(3),
    np.array([[1.0, 0.03, 4.3], [-0.03, 1.0, -3.1], [0.0, 0.0, 1.0]]),
    np.array([[0.97, 0.0, 6.2], [0.01, 0.99, 5.7], [2e-4, 0.0, 1.0]]),
    np.array([[1.04, -0.05, -5.5], [0.05, 1.03, 2.2], [0.0, 3e-4, 1.0]]),
    np.array([[1.0, 0.0, -3.5], [0.0, 1.0, -4.5], [0.0, 0.0, 1.0]]),
    np.array([[0.9, 0.02, 9.5], [-0.02, 0.92, 8.5], [-2e-4, 1e-4, 1.0]]),
]
CENTRES = [(50, 60), (65, 60), (80, 60), (95, 60), (110, 60), (70, 80)]


def texture(seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random((H, W, 3)).astype(np.float32), (0, 0), 2.0)
    noise = (noise - noise.min()) / (noise.max() - noise.min())
    return (0.1 + 0.5 * noise).astype(np.float32)


def highlight(cx, cy, radius=22.0, peak=0.35) -> np.ndarray:
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    return (peak * np.clip((radius - np.hypot(xs - cx, ys - cy)) / 5.0, 0, 1))[..., None]


def frames_of(truth) -> list[np.ndarray]:
    """8-bit frames: frame(x) = (truth + highlight)(H x)."""
    out = []
    for c, Hm in zip(CENTRES, HOMOGRAPHIES):
        lit = np.clip(truth + highlight(*c), 0, 1)
        f = cv2.warpPerspective(
            lit,
            Hm,
            (W, H),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        out.append(np.clip(np.rint(f * 255), 0, 255).astype(np.uint8))
    return out


def interior(valid: np.ndarray) -> np.ndarray:
    """``valid`` less a 1-pixel rim (image edge and coverage edge)."""
    inner = cv2.erode(
        valid.astype(np.uint8),
        np.ones((3, 3), np.uint8),
        borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return inner.astype(bool)


def frame_rims(frames, homographies, size=(W, H)) -> np.ndarray:
    """Pixels within 1 px of the edge of some frame's coverage. There a frame's sample touches
    its border by less than float32 can resolve, so whether it counts (and so the minimum) may
    differ between OpenCV and the kernel: the "1-pixel border" the parity excludes."""
    rim = np.zeros((size[1], size[0]), dtype=bool)
    kernel = np.ones((3, 3), np.uint8)
    for f, h in zip(frames, homographies):
        _, valid = warp_to_reference(np.zeros(f.shape[:2], np.float32), h, size)
        v = valid.astype(np.uint8)
        rim |= cv2.dilate(v, kernel).astype(bool) & ~cv2.erode(v, kernel).astype(bool)
    return rim


def reference_min(frames, homographies):
    return composite_min(
        warp_to_reference(
            f.astype(np.float32) * np.float32(LEVEL) if f.dtype == np.uint8 else f, h, (W, H)
        )
        for f, h in zip(frames, homographies)
    )


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("capture")
    (root / "frames").mkdir()
    entries = []
    for i, f in enumerate(frames_of(texture())):
        cv2.imwrite(str(root / f"frames/{i:04d}.png"), f)
        entries.append({"image": f"frames/{i:04d}.png"})
    (root / "frames/broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    entries.append({"image": "frames/broken.png"})
    (root / "capture.yaml").write_text(
        yaml.safe_dump({"difftex_capture": 1, "reference": 0, "frames": entries})
    )
    return root


def inputs(capture_dir):
    capture = open_capture(capture_dir)
    n = len(HOMOGRAPHIES)
    alignment = Alignment(homographies={i: HOMOGRAPHIES[i] for i in range(n)} | {n: np.eye(3)})
    scores = Scores(ncc={i: 0.9 for i in range(n + 1)}, kept=list(range(n + 1)))
    return {"capture": capture, "alignment": alignment, "scores": scores}


def ins_reference(capture_dir) -> np.ndarray:
    return open_capture(capture_dir).load(0)


def run_stage(stage, params=None, **ins):
    ctx = StageContext("composite", params=stage.defaults() | (params or {}), seed=0)
    return ctx, stage.run(ctx, **ins)["diffuse"]


def test_fused_minimum_matches_the_reference_within_one_level(ocl):
    frames = frames_of(texture())
    acc = FusedMinimum(ocl, W, H)
    for f, h in zip(frames, HOMOGRAPHIES):
        acc.add(f, h)
    image, valid = acc.result()
    ref_image, ref_valid = reference_min(frames, HOMOGRAPHIES)
    inner = interior(ref_valid)
    rims = frame_rims(frames, HOMOGRAPHIES)
    assert np.abs(image - ref_image)[inner & ~rims].max() < LEVEL
    # the rims are a 1-px band (13% of this small image) and even there nearly all agree
    assert rims.mean() < 0.2
    assert (np.abs(image - ref_image)[inner & rims].max(axis=-1) < LEVEL).mean() > 0.99
    # the masks agree except possibly on the rim of the covered area
    assert not np.any((valid != ref_valid) & inner)
    assert valid.sum() == pytest.approx(ref_valid.sum(), abs=W)


def test_partial_coverage_matches_the_reference_mask(ocl):
    """Frames that leave part of the reference uncovered: uncovered pixels are 0 and invalid."""
    frame = frames_of(texture())[0]
    shifts = [
        np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1]]) for dx, dy in [(30.25, 0), (25.5, 12.75)]
    ]
    acc = FusedMinimum(ocl, W, H)
    for h in shifts:
        acc.add(frame, h)
    image, valid = acc.result()
    ref_image, ref_valid = reference_min([frame, frame], shifts)
    assert ref_valid.mean() < 0.9  # the test needs uncovered pixels
    np.testing.assert_array_equal(valid, ref_valid)
    assert np.all(image[~valid] == 0)
    assert np.abs(image - ref_image)[valid].max() < LEVEL


def test_widths_that_are_not_a_multiple_of_8(ocl):
    """The kernel works on 8 pixels at a time; the last, partial block of a row must not leak."""
    frames = [f[:97, :157] for f in frames_of(texture(5))]
    acc = FusedMinimum(ocl, 157, 97)
    for f, h in zip(frames, HOMOGRAPHIES):
        acc.add(np.ascontiguousarray(f), h)
    image, valid = acc.result()
    ref_image, ref_valid = composite_min(
        warp_to_reference(f.astype(np.float32) * np.float32(LEVEL), h, (157, 97))
        for f, h in zip(frames, HOMOGRAPHIES)
    )
    assert image.shape == (97, 157, 3)
    inner = interior(ref_valid)
    rims = frame_rims(frames, HOMOGRAPHIES, (157, 97))
    assert np.abs(image - ref_image)[inner & ~rims].max() < LEVEL
    assert not np.any((valid != ref_valid) & inner)


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_16_bit_and_float_frames_are_scaled_like_the_reference(ocl, dtype):
    truth = texture(3)
    frames = []
    for c, Hm in zip(CENTRES[:3], HOMOGRAPHIES[:3]):
        f = cv2.warpPerspective(
            np.clip(truth + highlight(*c), 0, 1),
            Hm,
            (W, H),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        frames.append(np.rint(f * 65535).astype(np.uint16) if dtype == np.uint16 else f)
    acc = FusedMinimum(ocl, W, H)
    for f, h in zip(frames, HOMOGRAPHIES):
        acc.add(f, h)
    image, _ = acc.result()
    as_float = [
        f.astype(np.float32) / np.float32(65535) if dtype == np.uint16 else f for f in frames
    ]
    ref_image, ref_valid = reference_min(as_float, HOMOGRAPHIES[:3])
    inner = interior(ref_valid) & ~frame_rims(frames, HOMOGRAPHIES[:3])
    assert np.abs(image - ref_image)[inner].max() < 0.05 * LEVEL


def test_min_over_frames_opencl_matches_min_over_frames(ocl, capture_dir):
    ins = inputs(capture_dir)
    indices = list(range(len(HOMOGRAPHIES)))
    hs = ins["alignment"].homographies
    image, valid = min_over_frames_opencl(ocl, ins["capture"], hs, indices)
    ref_image, ref_valid = min_over_frames(ins["capture"], hs, indices)
    rims = frame_rims(frames_of(texture()), HOMOGRAPHIES)
    assert np.abs(image - ref_image)[interior(ref_valid) & ~rims].max() < LEVEL
    assert valid.all() and ref_valid.all()  # the reference frame covers everything


def test_stage_removes_the_highlights_like_compositor_min(ocl, capture_dir):
    ctx, diffuse = run_stage(MinOpenclCompositor(), **inputs(capture_dir))
    ref_ctx, ref = run_stage(MinCompositor(), **inputs(capture_dir))
    rims = frame_rims(frames_of(texture()), HOMOGRAPHIES)
    assert np.abs(diffuse.pixels - ref.pixels)[1:-1, 1:-1][~rims[1:-1, 1:-1]].max() < LEVEL
    np.testing.assert_array_equal(diffuse.valid, ref.valid)
    # the reference frame's highlight (at 50, 60, about 89 levels) is gone: the result is
    # within 4 levels of the truth there (resampling noise), the reference frame 60 above it
    truth, lit = texture(), ins_reference(capture_dir)
    spot = (slice(55, 66), slice(45, 56))
    assert (lit - truth)[spot].mean(axis=2).min() > 60 * LEVEL
    assert np.abs(diffuse.pixels - truth)[spot].max() < 4 * LEVEL
    assert ctx.record["frames_used"] == ref_ctx.record["frames_used"] == [0, 1, 2, 3, 4, 5]
    assert "6" in ctx.record["frames_skipped"]
    assert ctx.record["mean_darkening_levels"] == pytest.approx(
        ref_ctx.record["mean_darkening_levels"], abs=0.05
    )
    assert ctx.record["opencl_device"] == ocl.description
    assert any("frame 6 not composited" in w for w in ctx.warnings)
    assert diffuse.info["compositor"] == "compositor.min_opencl"


def test_debug_contact_sheet_is_made_without_full_size_warps(ocl, capture_dir):
    pictures = {}
    ctx = StageContext(
        "composite",
        params=MinOpenclCompositor.defaults(),
        debug_writer=lambda name, image: pictures.__setitem__(name, image),
    )
    MinOpenclCompositor().run(ctx, **inputs(capture_dir))
    sheet = pictures["composite-aligned"]
    assert sheet.dtype == np.uint8 and sheet.shape[0] > 100 and sheet.shape[1] > 300
    assert "composite-composite" in pictures


def test_host_memory_does_not_grow_with_the_frame_count(ocl):
    """Frames come from a generator: the peak traced host memory is the same for 3 and 12."""
    base = frames_of(texture())[0]

    def peak(n):
        acc = FusedMinimum(ocl, W, H)
        tracemalloc.start()
        for k in range(n):
            acc.add(base.copy(), HOMOGRAPHIES[k % len(HOMOGRAPHIES)])
        result = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        acc.result()
        return result

    peak(2)
    assert peak(12) < peak(3) + base.nbytes


def test_without_opencl_the_stage_is_compositor_min_with_one_warning(capture_dir, monkeypatch):
    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    ctx, diffuse = run_stage(MinOpenclCompositor(), **inputs(capture_dir))
    _, ref = run_stage(MinCompositor(), **inputs(capture_dir))
    np.testing.assert_array_equal(diffuse.pixels, ref.pixels)
    fallback = [w for w in ctx.warnings if "OpenCL" in w]
    assert len(fallback) == 1 and "reference implementation" in fallback[0]
    assert ctx.record["opencl_device"] is None


def test_without_opencl_strict_fails_naming_the_capture(capture_dir, monkeypatch):
    monkeypatch.setattr(opencl, "_state", opencl._State())
    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    with pytest.raises(StageError) as info:
        run_stage(MinOpenclCompositor(), {"strict": True}, **inputs(capture_dir))
    assert info.value.path.endswith("capture.yaml")
    assert "strict" in info.value.fix
