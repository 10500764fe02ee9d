"""A corpus of damaged frames made from good ones: each is detected and dropped with its reason
(or refused with exit 2 when it is the reference), and a run with a fifth of its frames damaged
still produces a texture.

Damage that no decoder reports: bytes flipped inside JPEG entropy-coded data often leave the
decoder in step (Huffman codes resynchronise), and libjpeg then returns a picture whose blocks
after the damage carry a wrong DC value, without a warning. What libjpeg does notice (its
"Corrupt JPEG data" warnings, which OpenCV only prints) makes the frame unusable
(:mod:`difftex.imageio`); the silent rest is found by its shape (:mod:`difftex.jpegdesync`),
and :func:`test_silent_jpeg_desync_is_not_used` checks that such frames are not used
(docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from helpers import entropy_span, flip_run, write_capture

from difftex.capture import open_capture
from difftex.cli import main
from difftex.errors import CaptureError
from difftex.imageio import _JPEG_DAMAGE, _decode_watching_stderr

REPO = Path(__file__).resolve().parent.parent


def jpeg_bytes(image: np.ndarray, quality: int = 95) -> bytes:
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def png_bytes(image: np.ndarray) -> bytes:
    return cv2.imencode(".png", image)[1].tobytes()


def flip_jpeg_entropy(jpeg: bytes, fraction: float) -> bytes:
    start, end = entropy_span(jpeg)
    return flip_run(jpeg, int(start + fraction * (end - start)))


def flip_png_idat(png: bytes) -> bytes:
    idat = png.index(b"IDAT")
    return flip_run(png, idat + 4 + 40, 4)


def corpus(image: np.ndarray) -> dict[str, tuple[str, bytes, str]]:
    """name -> (file suffix, file bytes, what the reason must say), all from one good frame."""
    png, jpg = png_bytes(image), jpeg_bytes(image)
    h, w = image.shape[:2]
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    rgba = cv2.cvtColor(image, cv2.COLOR_BGR2BGRA)
    deep = image.astype(np.uint16) * 257
    return {
        "png-truncated-header": (".png", png[:33], "truncated PNG"),
        "png-truncated-30%": (".png", png[: len(png) * 3 // 10], "truncated PNG"),
        "png-truncated-90%": (".png", png[: len(png) * 9 // 10], "truncated PNG"),
        "png-truncated-iend": (".png", png[:-12], "truncated PNG"),
        "png-flipped-idat": (".png", flip_png_idat(png), "cannot decode"),
        "png-iend-overwritten": (".png", png[:-8] + b"\0\0\0\0" + png[-4:], "truncated PNG"),
        "jpeg-truncated-header": (".jpg", jpg[:200], "truncated JPEG"),
        "jpeg-truncated-50%": (".jpg", jpg[: len(jpg) // 2], "truncated JPEG"),
        "jpeg-truncated-eoi": (".jpg", jpg[:-2], "truncated JPEG"),
        "jpeg-middle-removed": (
            ".jpg",
            jpg[: len(jpg) // 3] + jpg[2 * len(jpg) // 3 :],
            "damaged JPEG data",
        ),
        "jpeg-flipped-entropy-50%": (".jpg", flip_jpeg_entropy(jpg, 0.5), "damaged JPEG data"),
        "zero-bytes-png": (".png", b"", "empty image file"),
        "zero-bytes-jpeg": (".jpg", b"", "empty image file"),
        "png-named-jpg": (".jpg", png, "holds PNG data but is named .jpg"),
        "jpeg-named-png": (".png", jpg, "holds JPEG data but is named .png"),
        "text-named-png": (".png", b"this is not a picture\n" * 20, "cannot decode"),
        "sixteen-bit": (".png", png_bytes(deep), "uint16 but the reference is uint8"),
        "grey": (".png", png_bytes(grey), "grey"),
        "rgba": (".png", png_bytes(rgba), "alpha channel"),
        "other-size": (
            ".png",
            png_bytes(cv2.resize(image, (w // 2, h // 2))),
            f"is {w // 2}x{h // 2} but the reference is {w}x{h}",
        ),
    }


def copy_capture(src: Path, dst: Path) -> tuple[Path, dict]:
    shutil.copytree(src, dst)
    return dst, yaml.safe_load((dst / "capture.yaml").read_text())


def install(root: Path, doc: dict, index: int, suffix: str, data: bytes) -> None:
    """Replace frame ``index`` of the capture at ``root`` by ``data`` (named with ``suffix``)."""
    old = root / doc["frames"][index]["image"]
    old.unlink()
    name = f"frames/damaged-{index:04d}{suffix}"
    (root / name).write_bytes(data)
    doc["frames"][index]["image"] = name


def save(root: Path, doc: dict) -> None:
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["-q", *argv])
    return rc, err.getvalue()


def run_default(capture, out, *flags: str) -> tuple[int, str]:
    """:func:`cli` running pipelines/default.yaml on ``capture`` into ``out``."""
    default = REPO / "pipelines" / "default.yaml"
    return cli(["run", str(default), "--capture", str(capture), "--out", str(out), *flags])


@pytest.fixture()
def isolated_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))


def test_every_corrupt_variant_is_detected_with_its_reason(sim_capture, tmp_path):
    """One capture holding every variant: each frame is unusable, with the right reason, and
    nothing of it is decoded into a picture."""
    root, doc = copy_capture(sim_capture, tmp_path / "cap")
    good = cv2.imread(str(root / doc["frames"][1]["image"]))
    variants = corpus(good)
    frames = doc["frames"]
    while len(frames) < len(variants) + 1:
        frames.append(dict(frames[1 + len(frames) % 12]))
    doc.pop("ground_truth", None)
    (root / "ground_truth").exists() and shutil.rmtree(root / "ground_truth")
    for index, (suffix, data, _) in enumerate(variants.values(), start=1):
        frames[index] = dict(frames[index])
        name = f"frames/variant-{index:04d}{suffix}"
        (root / name).write_bytes(data)
        frames[index]["image"] = name
    save(root, doc)
    capture = open_capture(root)
    detected = {}
    for index, (name, (_, _, reason)) in enumerate(variants.items(), start=1):
        image, why = capture.try_load(index)
        assert image is None, f"{name} decoded into a picture"
        assert reason in why, (name, why)
        assert capture.unusable[index] == why
        detected[name] = why
    assert len(detected) == len(variants) == 20
    assert capture.try_load(0)[0] is not None  # the reference is fine


@pytest.mark.parametrize(
    "variant",
    [
        "png-truncated-90%",
        "jpeg-truncated-eoi",
        "jpeg-flipped-entropy-50%",
        "zero-bytes-png",
        "png-flipped-idat",
        "grey",
        "rgba",
        "png-named-jpg",
        "text-named-png",
    ],
)
def test_a_corrupt_reference_is_refused_with_exit_2(sim_capture, tmp_path, variant, isolated_cache):
    root, doc = copy_capture(sim_capture, tmp_path / "cap")
    good = cv2.imread(str(root / doc["frames"][0]["image"]))
    suffix, data, reason = corpus(good)[variant]
    install(root, doc, 0, suffix, data)
    save(root, doc)
    out = tmp_path / "out"
    rc, err = cli(
        ["run", str(REPO / "pipelines" / "numpy.yaml"), "--capture", str(root), "--out", str(out)]
    )
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert (
        lines[0].startswith(
            f"difftex: error: {root / doc['frames'][0]['image']}: the reference frame is unusable"
        )
        and reason in lines[0]
    ), err
    assert not out.exists()


def without_frames(src: Path, dst: Path, drop: list[int]) -> Path:
    """``src`` with frames ``drop`` left out of capture.yaml and of the ground truth."""
    root, doc = copy_capture(src, dst)
    truth_path = root / "ground_truth" / "truth.yaml"
    truth = yaml.safe_load(truth_path.read_text())
    keep = [i for i in range(len(doc["frames"])) if i not in drop]
    doc["frames"] = [doc["frames"][i] for i in keep]
    truth["frames"] = [truth["frames"][i] for i in keep]
    save(root, doc)
    truth_path.write_text(yaml.safe_dump(truth, sort_keys=False))
    return root


@pytest.mark.slow
def test_a_fifth_of_the_frames_damaged_still_gives_a_texture(sim_capture, tmp_path, isolated_cache):
    """The frames a clean run uses (besides the reference) are the ones damaged: each is
    dropped with its reason, the run succeeds on the others, and the result is as good as a
    run on the capture without those frames (losing the three best views costs accuracy:
    diffuse_mse 6.4 -> about 22 at this size, damaged or left out alike)."""
    clean_out = tmp_path / "clean"
    assert run_default(sim_capture, clean_out, "--no-cache", "--no-debug")[0] == 0
    clean = json.loads((clean_out / "report.json").read_text())
    used = [i for i in clean["frames"]["used"] if i != 0]
    assert len(used) == 3
    root, doc = copy_capture(sim_capture, tmp_path / "cap")
    kinds = ["jpeg-truncated-50%", "png-flipped-idat", "jpeg-flipped-entropy-50%"]
    expected = {}
    for index, kind in zip(used, kinds):
        good = cv2.imread(str(root / doc["frames"][index]["image"]))
        suffix, data, reason = corpus(good)[kind]
        install(root, doc, index, suffix, data)
        expected[str(index)] = reason
    save(root, doc)
    out = tmp_path / "out"
    rc, err = run_default(root, out, "--no-cache", "--no-debug")
    assert rc == 0, err
    report = json.loads((out / "report.json").read_text())
    frames = report["frames"]
    assert len(expected) / frames["total"] >= 0.2
    for index, reason in expected.items():
        assert reason in frames["dropped"][index], (index, frames["dropped"].get(index))
        assert int(index) not in frames["used"]
    assert (out / "texture.png").is_file() and len(frames["used"]) >= 3
    removed_out = tmp_path / "removed"
    removed = without_frames(sim_capture, tmp_path / "removed-cap", used)
    assert run_default(removed, removed_out, "--no-cache", "--no-debug")[0] == 0
    baseline = json.loads((removed_out / "report.json").read_text())["metrics"]
    metrics = report["metrics"]
    assert metrics["diffuse_mse"] < 1.25 * baseline["diffuse_mse"] + 1.0, (metrics, baseline)
    assert metrics["corner_error_px"] < baseline["corner_error_px"] + 0.5, (metrics, baseline)


def jpeg_capture(src: Path, dst: Path) -> tuple[Path, dict]:
    """``src`` with every frame re-encoded as JPEG (quality 95)."""
    root, doc = copy_capture(src, dst)
    for frame in doc["frames"]:
        old = root / frame["image"]
        data = jpeg_bytes(cv2.imread(str(old)))
        old.unlink()
        frame["image"] = frame["image"].replace(".png", ".jpg")
        (root / frame["image"]).write_bytes(data)
    save(root, doc)
    return root, doc


def test_jpeg_entropy_damage_is_dropped_with_its_reason(sim_capture, tmp_path):
    """Flipped runs at a quarter, half and three quarters of each frame's entropy data: libjpeg
    notices some (its warning is the reason), the desynchronisation check others (the offset is
    the reason); what both miss must be harmless (under 2 levels of mean damage)."""
    root, doc = jpeg_capture(sim_capture, tmp_path / "cap")
    originals = {}
    for index, frame in enumerate(doc["frames"][1:], start=1):
        path = root / frame["image"]
        originals[index] = cv2.imread(str(path))
        path.write_bytes(flip_jpeg_entropy(path.read_bytes(), (0.25, 0.5, 0.75)[index % 3]))
    capture = open_capture(root)
    by_libjpeg, by_desync, passed = 0, 0, {}
    for index in originals:
        image, why = capture.try_load(index)
        if image is None:
            if why.startswith("damaged JPEG data (libjpeg: Corrupt JPEG data"):
                by_libjpeg += 1
            else:
                assert why.startswith("damaged JPEG data: colours offset by"), why
                assert "libjpeg does not report" in why, why
                by_desync += 1
        else:
            clean = cv2.imdecode(np.frombuffer(jpeg_bytes(originals[index]), np.uint8), 1)
            passed[index] = float(np.abs(np.float32(capture.load_raw(index)) - clean).mean())
    print(
        f"\nlibjpeg reported {by_libjpeg} of 12 damaged frames, the desync check "
        f"{by_desync}; passed, mean damage in levels: {passed}"
    )
    assert by_libjpeg >= 6, (by_libjpeg, by_desync, passed)
    assert by_libjpeg + by_desync + len(passed) == 12
    assert all(damage <= 2.0 for damage in passed.values()), passed


def silent_desync(root: Path, doc: dict, index: int, monkeypatch) -> bool:
    """Damage frame ``index`` of ``root`` in place with the first flipped run (at 20 %..80 % of
    its entropy data) that libjpeg decodes without a warning and that changes the picture by
    more than 2 levels on average; False (frame untouched) if there is none."""
    path = root / doc["frames"][index]["image"]
    data = path.read_bytes()
    clean = cv2.imdecode(np.frombuffer(data, np.uint8), 1)
    with monkeypatch.context() as patch:
        patch.setenv("DIFFTEX_JPEG_DESYNC_CHECK", "0")
        for fraction in np.linspace(0.2, 0.8, 13):
            path.write_bytes(flip_jpeg_entropy(data, float(fraction)))
            try:
                image, why = open_capture(root).try_load(index)
            except CaptureError:  # the reference, damaged in a way libjpeg reports
                continue
            if image is not None and np.abs(np.float32(image) * 255 - np.float32(clean)).mean() > 2:
                return True
    path.write_bytes(data)
    return False


@pytest.mark.slow
def test_silent_jpeg_desync_is_not_used(sim_capture, tmp_path, isolated_cache, monkeypatch):
    """Frames the clean run used, damaged so that libjpeg says nothing: none is used again,
    each is dropped as desynchronised, and the run still makes its texture."""
    root, doc = jpeg_capture(sim_capture, tmp_path / "cap")
    out_clean = tmp_path / "clean"
    assert run_default(root, out_clean, "--no-cache", "--no-debug")[0] == 0
    used = [
        i for i in json.loads((out_clean / "report.json").read_text())["frames"]["used"] if i != 0
    ]
    silent = [i for i in used if silent_desync(root, doc, i, monkeypatch)]
    assert len(silent) >= 2, "too few silent desyncs found to test with"
    out = tmp_path / "out"
    assert run_default(root, out, "--no-cache", "--no-debug")[0] == 0
    frames = json.loads((out / "report.json").read_text())["frames"]
    assert not set(silent) & set(frames["used"]), (silent, frames["used"], frames["dropped"])
    for i in silent:
        assert "libjpeg does not report" in frames["dropped"][str(i)], frames["dropped"]
    assert (out / "texture.png").is_file()


FIXTURES = Path(__file__).resolve().parent / "fixtures"


def test_the_desync_fixture_is_silent_damage():
    """tests/fixtures/desync-reference.jpg is desync-reference-clean.jpg (the studio capture's
    reference, quality 95) with 16 bytes flipped at 20 % of its entropy data: libjpeg decodes
    it without a warning, and a band of the picture is 34 levels darker."""
    clean = (FIXTURES / "desync-reference-clean.jpg").read_bytes()
    damaged = (FIXTURES / "desync-reference.jpg").read_bytes()
    assert flip_jpeg_entropy(clean, 0.2) == damaged
    picture, messages = _decode_watching_stderr(damaged)
    assert picture is not None and not _JPEG_DAMAGE.search(messages), messages
    diff = np.float32(picture) - cv2.imdecode(np.frombuffer(clean, np.uint8), 1)
    assert np.abs(diff).mean() > 20
    assert np.abs(diff[:48]).max() == 0 and np.median(diff[64:]) < -20


def test_silent_desync_of_the_reference_is_refused(tmp_path, isolated_cache):
    root = write_capture(tmp_path / "cap", n_frames=4, size=(320, 240))
    doc = yaml.safe_load((root / "capture.yaml").read_text())
    install(root, doc, 0, ".jpg", (FIXTURES / "desync-reference.jpg").read_bytes())
    save(root, doc)
    code, err = run_default(root, tmp_path / "out", "--no-debug")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert "libjpeg does not report" in err and "damaged-0000.jpg" in err, err
    assert "from pixel row 48" in err and "Y -34" in err, err
    assert not (tmp_path / "out").exists()


def write_exr(path: Path, image: np.ndarray) -> None:
    """A float32 EXR (BGR like OpenCV's): OpenCV's writer where it has one, else Mitsuba's."""
    if cv2.haveImageWriter(str(path)):
        assert cv2.imwrite(str(path), image)
        return
    import mitsuba as mi

    rgb = image[..., ::-1] if image.ndim == 3 else image
    mi.Bitmap(np.ascontiguousarray(rgb, dtype=np.float32)).write(str(path))


def float_capture(
    root: Path, suffix: str, n_frames: int = 3, seed: int = 5
) -> tuple[Path, dict, list]:
    """A capture of seeded float32 frames (linear, 0..1.5) stored with ``suffix``."""
    rng = np.random.default_rng(seed)
    (root / "frames").mkdir(parents=True)
    images, frames = [], []
    for i in range(n_frames):
        image = rng.uniform(0, 1.5, (48, 64, 3)).astype(np.float32)
        name = f"frames/{i:04d}{suffix}"
        if suffix == ".exr":
            write_exr(root / name, image)
        else:
            assert cv2.imwrite(str(root / name), image)
        images.append(image)
        frames.append({"image": name})
    doc = {"difftex_capture": 1, "reference": 0, "frames": frames}
    save(root, doc)
    return root, doc, images


def test_exr_frames_load_with_their_values(tmp_path):
    root, doc, images = float_capture(tmp_path / "cap", ".exr")
    capture = open_capture(root)
    assert capture.dtype == np.float32 and (capture.width, capture.height) == (64, 48)
    for index, image in enumerate(images):
        loaded = capture.load(index)
        assert loaded.shape == (48, 64, 3)
        np.testing.assert_array_equal(loaded, image)  # BGR order kept, no scaling


def test_a_damaged_exr_is_dropped_with_its_reason(tmp_path):
    root, doc, _ = float_capture(tmp_path / "cap", ".exr")
    path = root / doc["frames"][1]["image"]
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    image, why = open_capture(root).try_load(1)
    assert image is None and "cannot decode image" in why, why


@pytest.mark.parametrize(
    "value, reason",
    [
        (1e30, "outside the radiometric range"),
        (np.nan, "non-finite"),
        (np.inf, "non-finite"),
        (-5.0, "outside the radiometric range"),
    ],
)
def test_absurd_float_tiff_values_are_refused(tmp_path, isolated_cache, value, reason):
    """A block of 1e30 (or NaN, infinity, -5) in a float32 TIFF: dropped with the reason as a
    frame, exit 2 naming the file as the reference, never an assertion in a stage."""
    root, doc, _ = float_capture(tmp_path / "cap", ".tif", n_frames=4)
    for index in (0, 2):
        path = root / doc["frames"][index]["image"]
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        image[10:20, 10:30] = value
        assert cv2.imwrite(str(path), image)
    capture_error = None
    try:
        open_capture(root)
    except CaptureError as exc:
        capture_error = str(exc)
    assert capture_error and "0000.tif" in capture_error and reason in capture_error
    doc["reference"] = 1
    save(root, doc)
    image, why = open_capture(root).try_load(2)
    assert image is None and reason in why, why
    doc["reference"] = 0
    save(root, doc)
    out = tmp_path / "out"
    rc, err = run_default(root, out, "--no-debug")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "frames/0000.tif" in err and reason in err, err
    assert not out.exists()


def sparse_frame(path: Path, size: int = 2**31) -> None:
    """A valid 64x48 PNG padded (sparsely, no disk used) to ``size`` bytes."""
    data = png_bytes(np.full((48, 64, 3), 100, np.uint8))
    with open(path, "wb") as f:
        f.write(data)
        f.truncate(size)


def test_a_2_gib_frame_is_dropped_by_its_size_before_it_is_read(tmp_path, isolated_cache):
    root = write_capture(tmp_path / "cap", n_frames=4)
    doc = yaml.safe_load((root / "capture.yaml").read_text())
    sparse_frame(root / doc["frames"][2]["image"])
    capture = open_capture(root)
    why = capture.unusable[2]
    assert why.startswith("file of 2147483648 bytes is larger than a 64x48 picture can need"), why
    assert capture.try_load(2) == (None, why)
    capture.digest()  # does not read the padded file either
    sparse_frame(root / doc["frames"][0]["image"])
    out = tmp_path / "out"
    rc, err = run_default(root, out, "--no-debug")
    assert rc == 2 and "frames/0000.png" in err and "2147483648 bytes" in err, err
    assert not out.exists()


def test_the_2_gib_frame_costs_little_memory(tmp_path):
    """Peak memory of a process that opens the capture and loads every frame: under 1 GB (the
    padded file is never read into memory)."""
    import subprocess
    import sys
    import textwrap

    root = write_capture(tmp_path / "cap", n_frames=3)
    doc = yaml.safe_load((root / "capture.yaml").read_text())
    sparse_frame(root / doc["frames"][1]["image"])
    script = textwrap.dedent(f"""
        import resource
        from difftex.capture import open_capture
        capture = open_capture({str(root)!r})
        capture.digest()
        print([capture.try_load(i)[1] is None for i in range(3)],
              resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
    """)
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True
    )
    usable, peak = result.stdout.split("]")
    assert usable + "]" == "[True, False, True]"
    assert int(peak) < 2**30, peak
