"""The JPEG desynchronisation check (difftex.jpegdesync): damage libjpeg does not report is
found, clean pictures of many kinds are not flagged, and the MCU comes from the header."""

from __future__ import annotations

import random
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import entropy_span, flip_run

from difftex.errors import FrameError
from difftex.imageio import _JPEG_DAMAGE, _decode_watching_stderr, read_image
from difftex.jpegdesync import find_dc_desync, mcu_size

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def encode(image: np.ndarray, quality: int = 92, sampling=None) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality]
    if sampling is not None:
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling]
    return cv2.imencode(".jpg", image, params)[1].tobytes()


def decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def test_mcu_size_from_the_sampling_factors():
    image = np.zeros((40, 48, 3), np.uint8)
    assert mcu_size(encode(image, sampling=cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420)) == (16, 16)
    assert mcu_size(encode(image, sampling=cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422)) == (16, 8)
    assert mcu_size(encode(image, sampling=cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444)) == (8, 8)
    assert mcu_size(encode(np.zeros((40, 48), np.uint8))) == (8, 8)
    assert mcu_size(b"\xff\xd8\xff\xd9") is None


@pytest.fixture(scope="module")
def frames(sim_capture_factory):
    """Good 8-bit frames of three scenes (textured, plain with prints, two materials)."""
    out = []
    for scene in ("studio", "featureless_plate", "two_materials"):
        root = sim_capture_factory(scene)
        out += [cv2.imread(str(p)) for p in sorted((root / "frames").iterdir())[::2]]
    return out


@pytest.mark.slow
def test_damage_libjpeg_misses_is_found_and_clean_frames_are_not_flagged(frames):
    """Random flipped runs (1, 4 or 16 bytes) in the entropy data of each frame: of the damaged
    pictures libjpeg returns without a warning that differ from the clean one by more than 2
    levels on average, the check finds at least 85 %; none of the clean ones (quality 95, 85 and
    70; 4:2:0 and 4:4:4) is flagged."""
    rng = random.Random(3)
    silent = found = 0
    for image in frames:
        for quality in (95, 85, 70):
            for sampling in (
                cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420,
                cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
            ):
                data = encode(image, quality, sampling)
                assert find_dc_desync(decode(data), mcu_size(data)) is None, (quality, sampling)
        data = encode(image)
        clean = decode(data).astype(np.float32)
        start, end = entropy_span(data)
        for _ in range(8):
            damaged = flip_run(data, rng.randrange(start, end - 20), rng.choice([1, 4, 16]))
            picture, messages = _decode_watching_stderr(damaged)
            if picture is None or _JPEG_DAMAGE.search(messages):
                continue  # libjpeg reports this one
            if np.abs(picture.astype(np.float32) - clean).mean() <= 2:
                continue  # harmless
            silent += 1
            found += find_dc_desync(picture, mcu_size(damaged)) is not None
    print(f"\nsilent damage found: {found} of {silent}")
    assert silent >= 20
    assert found >= 0.85 * silent, (found, silent)


def test_a_pure_dc_offset_from_one_mcu_on_is_found_and_located():
    """The model itself: a textured picture whose Y is offset by 6 levels from MCU (row 5,
    column 7) to the end, as libjpeg would decode a desynchronised DC predictor."""
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(40, 200, (320, 480, 3)).astype(np.float32), (0, 0), 2)
    ycc = cv2.cvtColor(base, cv2.COLOR_BGR2YCrCb)
    h, w = ycc.shape[:2]
    order = np.arange((h // 16) * (w // 16)).reshape(h // 16, w // 16)
    shifted = np.kron(order >= 5 * (w // 16) + 7, np.ones((16, 16))).astype(bool)
    ycc[..., 0][shifted] += 6
    damaged = np.clip(cv2.cvtColor(ycc, cv2.COLOR_YCrCb2BGR), 0, 255).round().astype(np.uint8)
    found = find_dc_desync(damaged, (16, 16))
    assert found is not None
    assert (found.row, found.column) == (5 * 16, 7 * 16)
    assert abs(found.offset[0] - 6) < 1.0 and abs(found.offset[1]) < 1 and abs(found.offset[2]) < 1
    clean = np.clip(base, 0, 255).round().astype(np.uint8)
    assert find_dc_desync(clean, (16, 16)) is None


@pytest.mark.skipif(not (SHARED / "oxford" / "wall").is_dir(), reason="shared data absent")
def test_real_photos_and_textures_are_not_flagged():
    paths = sorted((SHARED / "oxford" / "wall").glob("img*.ppm")) + sorted(
        (SHARED / "textures").glob("*.jpg")
    )
    assert paths
    for path in paths:
        image = cv2.imread(str(path))
        for quality in (95, 75):
            data = encode(image, quality)
            assert find_dc_desync(decode(data), mcu_size(data)) is None, (path.name, quality)


def test_read_image_refuses_a_desynchronised_jpeg_and_the_switch_turns_it_off(
    tmp_path, monkeypatch
):
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.uniform(40, 200, (256, 320, 3)).astype(np.float32), (0, 0), 2)
    data = encode(base.astype(np.uint8), 95)
    start, end = entropy_span(data)
    for position in range(start + (end - start) // 3, end - 20, 97):
        damaged = flip_run(data, position, 16)
        path = tmp_path / "frame.jpg"
        path.write_bytes(damaged)
        try:
            monkeypatch.setenv("DIFFTEX_JPEG_DESYNC_CHECK", "0")
            picture = read_image(path)
        except FrameError:
            continue  # libjpeg reported it
        if np.abs(picture.astype(np.float32) - decode(data)).mean() > 4:
            break
    else:
        pytest.fail("no silent damage found")
    monkeypatch.setenv("DIFFTEX_JPEG_DESYNC_CHECK", "1")
    with pytest.raises(FrameError) as info:
        read_image(path)
    assert "libjpeg does not report" in info.value.message
    assert "frame.jpg" in str(info.value)


def clean_picture(kind: str, rng: np.random.Generator, size=(240, 320)) -> np.ndarray:
    """A seeded synthetic 8-bit BGR picture of one kind; the grid-aligned kinds put edges on
    the MCU boundaries, where a desynchronisation's steps are looked for."""
    h, w = size
    if kind == "smooth":
        sigma = rng.uniform(1, 6)
        base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), sigma)
        base = (base - base.mean()) * rng.uniform(2, 8) + rng.uniform(60, 200)
    elif kind == "gradient":
        yy, xx = np.mgrid[:h, :w].astype(np.float32)
        base = np.stack(
            [
                rng.uniform(-0.6, 0.6) * yy + rng.uniform(-0.4, 0.4) * xx + rng.uniform(20, 200)
                for _ in range(3)
            ],
            -1,
        )
        base += rng.normal(0, rng.uniform(0, 3), base.shape)
    elif kind in ("tiles", "rectangles"):
        step = 16 if kind == "tiles" else None
        base = np.full((h, w, 3), rng.uniform(20, 230, 3), np.float32)
        for _ in range(int(rng.integers(3, 12))):
            if step:  # edges on the 16-pixel grid
                y0, x0 = rng.integers(0, h // step) * step, rng.integers(0, w // step) * step
                y1 = min(h, y0 + rng.integers(1, 8) * step)
                x1 = min(w, x0 + rng.integers(1, 12) * step)
            else:
                y0, x0 = rng.integers(0, h - 8), rng.integers(0, w - 8)
                y1, x1 = y0 + rng.integers(8, h // 2), x0 + rng.integers(8, w // 2)
            base[y0:y1, x0:x1] = rng.uniform(0, 255, 3)
        base += rng.normal(0, rng.uniform(0, 6), base.shape)
    elif kind == "stripes":
        period = rng.choice([16, 32, 48]) if rng.random() < 0.5 else rng.uniform(5, 60)
        yy = np.arange(h, dtype=np.float32)[:, None, None]
        base = np.broadcast_to(
            np.where(
                (yy // (period / 2)) % 2 == 0, rng.uniform(0, 120, 3), rng.uniform(120, 255, 3)
            ),
            (h, w, 3),
        ).astype(np.float32)
        base = base + rng.normal(0, 4, base.shape)
    else:  # "noise": independent pixels
        base = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    return np.clip(base, 0, 255).round().astype(np.uint8)


@pytest.mark.slow
def test_fifty_seeded_clean_pictures_are_never_flagged():
    """False positives: 50 seeded synthetic pictures (smooth texture, gradients, grid-aligned
    tiles, free rectangles, stripes, noise), each encoded at two qualities from 95 to 40 and in
    4:2:0 or 4:4:4, none flagged."""
    kinds = ("smooth", "gradient", "tiles", "rectangles", "stripes", "noise")
    qualities = (95, 85, 70, 55, 40)
    samplings = (cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444)
    flagged = []
    for n in range(50):
        rng = np.random.default_rng(1000 + n)
        kind = kinds[n % len(kinds)]
        image = clean_picture(kind, rng)
        for quality in (qualities[n % 5], qualities[(n + 2) % 5]):
            data = encode(image, quality, samplings[n % 2])
            found = find_dc_desync(decode(data), mcu_size(data))
            if found is not None:
                flagged.append((n, kind, quality, found))
    assert not flagged, flagged
