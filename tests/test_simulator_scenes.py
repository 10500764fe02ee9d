"""Scene files, generators, the `simulate` command, the render cache and the sample capture."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from difftex.capture import open_capture
from difftex.errors import DifftexError, OutputError, YamlError
from difftex.simulator import load_scene
from difftex.simulator import sample as sample_mod
from difftex.simulator.cache import build_atomically, cache_root
from difftex.simulator.cli import register
from difftex.simulator.scene import builtin_scene_path
from difftex.simulator.testing import make_capture
from difftex.simulator.textures import GENERATORS, TextureSpec, albedo

SCENES = Path(__file__).resolve().parent.parent / "scenes"
TINY = {
    "camera.width": 64,
    "camera.height": 48,
    "trajectory.frames": 2,
    "render.spp": 1,
    "render.supersample": 1,
}


def _scene_file(tmp_path, text: str, name: str = "scene.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_at_least_eight_scenes_validate():
    files = sorted(SCENES.glob("*.yaml"))
    names = {p.stem for p in files}
    assert len(files) >= 8
    assert {
        "studio",
        "sun_clipped",
        "mirror",
        "low_albedo",
        "low_light_jpeg",
        "featureless_plate",
        "two_materials",
        "real_hdr",
    } <= names
    for path in files:
        scene = load_scene(path)
        assert scene.name == path.stem


@pytest.mark.render
@pytest.mark.parametrize("name", sorted(p.stem for p in SCENES.glob("*.yaml")))
def test_every_scene_renders_a_loadable_capture(name, tmp_path):
    out = make_capture(tmp_path / name, name, sets=TINY)
    cap = open_capture(out)
    assert len(cap.frames) == 3 and cap.truth is not None
    assert cap.truth.material_corners.shape == (4, 2)
    scene = load_scene(SCENES / f"{name}.yaml")
    expected = np.uint16 if scene.camera.bit_depth == 16 else np.uint8
    assert cap.dtype == expected
    if scene.camera.jpeg_quality is not None:
        assert cap.frames[1].image.endswith(".jpg")


def test_scene_errors_name_file_line_and_fix(tmp_path):
    path = _scene_file(
        tmp_path,
        "difftex_scene: 1\nmaterial:\n  albedo: {generator: tiles}\n"
        "  sise_m: [0.2, 0.1]\nenvironment: {type: studio}\n",
    )
    with pytest.raises(YamlError) as exc:
        load_scene(path)
    assert exc.value.line == 4 and "did you mean 'size_m'" in str(exc.value)
    good = _scene_file(
        tmp_path,
        "difftex_scene: 1\nmaterial:\n  albedo: {generator: wood}\nenvironment: {type: studio}\n",
        "good.yaml",
    )
    with pytest.raises(YamlError, match="camera.width must be an integer"):
        load_scene(good, ["camera.width=wide"])
    with pytest.raises(YamlError, match="not key=value"):
        load_scene(good, ["camera.width"])
    with pytest.raises(YamlError, match="generator must be one of"):
        load_scene(good, ["material.albedo.generator=marble"])
    with pytest.raises(YamlError, match="file not found"):
        load_scene(good, ["material.albedo={image: nothere.png}"])
    with pytest.raises(YamlError, match="only for type: hdr"):
        load_scene(good, ["environment.file=x.hdr"])
    assert load_scene(good, ["camera.width=320", "trajectory.frames=5"]).camera.width == 320
    from difftex.simulator.scene import validate_scene_file

    validate_scene_file(good)
    with pytest.raises(YamlError):
        validate_scene_file(path)


def test_generators_are_seeded_distinct_and_textured():
    shape, size = (60, 80), (0.2, 0.15)
    outputs = {}
    for name in GENERATORS:
        a, lin = albedo(TextureSpec(name), shape, size, seed=3)
        b, _ = albedo(TextureSpec(name), shape, size, seed=3)
        assert a.dtype == np.uint8 and a.shape == shape + (3,)
        assert np.array_equal(a, b)
        assert lin.min() >= 0 and lin.max() <= 1
        outputs[name] = a
        if name != "constant":
            assert a.std() > 3, name
        if name not in ("constant", "checker"):  # the two deterministic patterns
            c, _ = albedo(TextureSpec(name), shape, size, seed=4)
            assert not np.array_equal(a, c), name
    # the printed page is mostly paper with a few percent of dark strokes
    page = albedo(TextureSpec("page"), (300, 400), size, seed=3)[0].mean(axis=2)
    assert 0.02 < np.mean(page < 128) < 0.3
    assert np.median(page) > 200


def _cli(argv):
    parser = argparse.ArgumentParser(prog="difftex")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.mark.render
def test_simulate_command_caches_and_guards_output(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "cache"))
    sets = [f"--set={k}={v}" for k, v in TINY.items()]
    out = tmp_path / "out"
    assert _cli(["simulate", "studio", "--out", str(out), *sets]) == 0
    assert open_capture(out).truth is not None
    cached = list((tmp_path / "cache" / "captures").iterdir())
    assert len(cached) == 1
    first = (cached[0] / "frames" / "0001.png").stat().st_mtime_ns
    capsys.readouterr()
    with pytest.raises(OutputError, match="not empty"):
        _cli(["simulate", "studio", "--out", str(out), *sets])
    assert _cli(["simulate", "studio", "--out", str(out), "--force", *sets]) == 0
    assert "cached render" in capsys.readouterr().out
    assert (cached[0] / "frames" / "0001.png").stat().st_mtime_ns == first
    assert (out / "frames" / "0001.png").read_bytes() == (
        cached[0] / "frames" / "0001.png"
    ).read_bytes()
    # another override is another cache entry
    assert (
        _cli(["simulate", "studio", "--out", str(tmp_path / "o2"), *sets, "--set", "seed=11"]) == 0
    )
    assert len(list((tmp_path / "cache" / "captures").iterdir())) == 2
    with pytest.raises(DifftexError):
        _cli(["simulate", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o3")])
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "keep.txt").write_text("x")
    with pytest.raises(OutputError, match="holds no capture"):
        _cli(["simulate", "studio", "--out", str(tmp_path / "junk"), "--force", *sets])
    assert (tmp_path / "junk" / "keep.txt").exists()


def test_cache_root_precedence(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFTEX_CACHE_DIR", str(tmp_path / "a"))
    assert cache_root() == tmp_path / "a"
    assert cache_root(tmp_path / "b") == tmp_path / "b"
    monkeypatch.delenv("DIFFTEX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "difftex"


def test_concurrent_builds_leave_one_complete_capture(tmp_path):
    final = tmp_path / "captures" / "x"
    barrier = threading.Barrier(4)
    built = []

    def build(tmp: Path):
        barrier.wait()
        (tmp / "frames").mkdir()
        (tmp / "frames" / "0000.png").write_bytes(b"frame" * 1000)
        (tmp / "capture.yaml").write_text(f"built by {threading.get_ident()}\n")
        built.append(tmp)

    threads = [threading.Thread(target=build_atomically, args=(final, build)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(built) == 4
    assert (final / "capture.yaml").read_text().startswith("built by")
    assert (final / "frames" / "0000.png").stat().st_size == 5000
    assert sorted(p.name for p in final.parent.iterdir()) == ["x"]


def _tiny_sample(tmp_path) -> Path:
    tiny = tmp_path / "sample.yaml"
    tiny.write_text(
        sample_mod.SAMPLE_SCENE.read_text()
        .replace("width: 640", "width: 64")
        .replace("height: 480", "height: 48")
        .replace("frames: 29", "frames: 2")
    )
    return tiny


@pytest.mark.render
def test_sample_capture_builds_once_and_reuses(tmp_path, monkeypatch):
    monkeypatch.setattr(sample_mod, "SAMPLE_SCENE", _tiny_sample(tmp_path))
    results = []
    threads = [
        threading.Thread(
            target=lambda: results.append(sample_mod.sample_capture(tmp_path / "cache"))
        )
        for _ in range(2)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 2 and results[0] == results[1]
    cap = open_capture(results[0])
    assert len(cap.frames) == 3 and cap.width == 64
    stamp = (results[0] / "capture.yaml").stat().st_mtime_ns
    assert sample_mod.sample_capture(tmp_path / "cache") == results[0]
    assert (results[0] / "capture.yaml").stat().st_mtime_ns == stamp
    assert [p.name for p in (tmp_path / "cache" / "captures").iterdir()] == [results[0].name]


@pytest.mark.render
@pytest.mark.slow
def test_concurrent_first_use_from_two_processes(tmp_path):
    code = (
        "import sys; from difftex.simulator.cache import cached_capture; "
        "from difftex.simulator.scene import load_scene; "
        "print(cached_capture(load_scene(sys.argv[1]), sys.argv[2]))"
    )
    scene = _tiny_sample(tmp_path)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(scene), str(tmp_path / "cache")],
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=300)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert outs[0] == outs[1]
    assert [p.name for p in (tmp_path / "cache" / "captures").iterdir()] == [Path(outs[0]).name]
    assert len(open_capture(outs[0]).frames) == 3


@pytest.mark.render
@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("DIFFTEX_SLOW"), reason="set DIFFTEX_SLOW=1 (~1 minute)")
def test_builtin_sample_capture(tmp_path):
    path = sample_mod.sample_capture(tmp_path)
    cap = open_capture(path)
    assert len(cap.frames) == 30 and (cap.width, cap.height) == (640, 480)


def test_builtin_scene_lookup():
    assert builtin_scene_path("studio") == SCENES / "studio.yaml"
    assert builtin_scene_path("sample").name == "sample.yaml"
    with pytest.raises(YamlError, match="no built-in scene"):
        builtin_scene_path("nonesuch")


def test_exposure_jitter_keys_validate(tmp_path):
    """camera.exposure_jitter / white_balance_jitter parse (default 0) and bad values name the
    line, through the same path `difftex validate` takes."""
    from difftex.simulator.scene import validate_scene_file

    body = "difftex_scene: 1\nmaterial:\n  albedo: {generator: wood}\nenvironment: {type: studio}\n"
    assert load_scene(_scene_file(tmp_path, body, "plain.yaml")).camera.exposure_jitter == 0.0
    good = _scene_file(
        tmp_path,
        body + "camera:\n  exposure_jitter: 0.05\n  white_balance_jitter: 0.01\n",
        "jitter.yaml",
    )
    validate_scene_file(good)
    camera = load_scene(good).camera
    assert (camera.exposure_jitter, camera.white_balance_jitter) == (0.05, 0.01)
    bad = _scene_file(
        tmp_path,
        body + "camera:\n  exposure_jitter: 0.05\n  white_balance_jitter: lots\n",
        "bad.yaml",
    )
    with pytest.raises(YamlError) as exc:
        validate_scene_file(bad)
    assert exc.value.line == 7 and "white_balance_jitter" in str(exc.value)
    with pytest.raises(YamlError, match="exposure_jitter must be <= 0.5"):
        load_scene(good, ["camera.exposure_jitter=0.9"])
