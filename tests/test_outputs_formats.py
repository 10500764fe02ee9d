"""The outputs texture artists use (issue 17 item 5): texture.exr (linear light), material.gltf
(read back with pygltflib), 16-bit texture.png from 16-bit frames, the reprojectors'
``power_of_two`` and ``tileable``, and preview.png (the simulator's Mitsuba previewer).

A synthetic capture of a smooth colour pattern and a pipeline of one test stage (the reference
frame as the diffuse image), ``fitter.manual`` and the reprojector, so each run takes a second.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from difftex import products
from difftex.artifacts import Image
from difftex.capture import Capture, open_capture
from difftex.imageio import encode_exr, read_image
from difftex.pipeline import load_pipeline
from difftex.plugins.reproject import finish
from difftex.registry import Registry
from difftex.runner import run_pipeline
from difftex.stage import Stage
from difftex.transfer import capture_transfer, srgb_to_linear

W, H = 160, 120
CORNERS = [20, 15, 140, 15, 140, 105, 20, 105]  # a 120 x 90 texel rectangle (aspect 4:3)


class ReferenceDiffuse(Stage):
    name = "test.reference_diffuse"
    summary = "the reference frame as the diffuse image"
    inputs = {"capture": Capture}
    outputs = {"diffuse": Image}
    products = {"diffuse": "diffuse.png"}

    def run(self, ctx, capture):
        return {"diffuse": Image(capture.load(capture.reference))}


def pattern(seed: int = 0) -> np.ndarray:
    """A smooth, colourful float BGR picture in [0.05, 0.95]."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    rng = np.random.default_rng(seed)
    chans = [
        0.5
        + 0.45
        * np.sin(x / (7 + 3 * c) + rng.uniform(0, 6))
        * np.cos(y / (9 + 2 * c) + rng.uniform(0, 6))
        for c in range(3)
    ]
    return np.stack(chans, axis=-1).astype(np.float32)


def make_capture(root: Path, dtype=np.uint8, extra: dict | None = None) -> Path:
    (root / "frames").mkdir(parents=True)
    scale = 255 if dtype == np.uint8 else 65535
    for i in range(2):
        cv2.imwrite(str(root / f"frames/{i:04d}.png"), np.rint(pattern() * scale).astype(dtype))
    doc = {
        "difftex_capture": 1,
        "reference": 0,
        "frames": [{"image": f"frames/{i:04d}.png"} for i in range(2)],
        "camera": {
            "width": W,
            "height": H,
            "fx": 150.0,
            "fy": 150.0,
            "cx": W / 2 - 0.5,
            "cy": H / 2 - 0.5,
        },
    }
    doc.update(extra or {})
    (root / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


def pipeline_text(reproject: str = "reprojector.warp", **params) -> str:
    stage = {"id": "reproject", "use": reproject}
    if params:
        stage["with"] = params
    return yaml.safe_dump(
        {
            "difftex_pipeline": 1,
            "name": "formats",
            "seed": 0,
            "stages": [
                {"id": "diffuse", "use": "test.reference_diffuse"},
                {
                    "id": "fit",
                    "use": "fitter.manual",
                    "with": {"corners": CORNERS, "aspect": 4 / 3},
                },
                stage,
            ],
        },
        sort_keys=False,
    )


@pytest.fixture(scope="module")
def registry():
    r = Registry()
    r.load_entry_points()
    r.add(ReferenceDiffuse, "tests")
    return r


def run(tmp_path, registry, capture_dir, name="out", previewer=None, **params) -> Path:
    pipe = tmp_path / f"{name}.yaml"
    pipe.write_text(pipeline_text(**params))
    out = tmp_path / name
    run_pipeline(
        load_pipeline(pipe, registry),
        open_capture(capture_dir),
        out,
        cache_dir=tmp_path / "cache",
        debug=False,
        previewer=previewer,
    )
    return out


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory, registry):
    tmp = tmp_path_factory.mktemp("formats")
    return run(tmp, registry, make_capture(tmp / "cap"))


def read_exr(path: Path) -> np.ndarray:
    return read_image(path)  # difftex's own EXR reader (the OpenEXR package): BGR float32


# ------------------------------------------------------------------------ texture.exr


def test_texture_exr_is_the_png_in_linear_light(plain_run):
    png = cv2.imread(str(plain_run / "texture.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.shape == (90, 120, 3)
    exr = read_exr(plain_run / "texture.exr")
    assert exr.dtype == np.float32 and exr.shape == png.shape
    # exactly the PNG decoded with the sRGB curve (IEC 61966-2-1), independently computed
    c = png.astype(np.float64) / 255
    want = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    assert np.abs(exr - want).max() < 1e-6
    assert exr.min() < 0.1 < 0.5 < exr.max()  # linear: darks pushed down, not a copy of the PNG


def test_run_files_are_recorded_in_the_manifest(plain_run):
    report = json.loads((plain_run / "report.json").read_text())
    for name in ("texture.png", "texture.exr", "material.gltf"):
        assert name in report["outputs"], name
        assert report["outputs"][name]["size"] == (plain_run / name).stat().st_size
    for name in ("preview.png", "texture_tileable.png", "roughness.png"):  # off by default
        assert not (plain_run / name).exists() and name not in report["outputs"]


def test_exr_writer_round_trips_and_is_deterministic():
    rng = np.random.default_rng(3)
    img = rng.uniform(0, 4, (7, 9, 3)).astype(np.float32)  # linear light may exceed 1
    data = encode_exr(img)
    assert data == encode_exr(img.copy())
    import io

    import OpenEXR

    with OpenEXR.File(io.BytesIO(data)) as exr:
        rgb = exr.channels()["RGB"].pixels
    assert np.array_equal(rgb, img[..., ::-1])  # stored as RGB, values untouched


def test_linear_capture_texture_exr_is_not_decoded(tmp_path, registry):
    cap = make_capture(tmp_path / "cap", extra={"metadata": {"sensor": {"tone_curve": "linear"}}})
    assert capture_transfer({"sensor": {"tone_curve": "linear"}}, 8) == "linear"
    out = run(tmp_path, registry, cap)
    png = cv2.imread(str(out / "texture.png"), cv2.IMREAD_UNCHANGED)
    assert np.abs(read_exr(out / "texture.exr") - png / 255.0).max() < 1e-6


# ------------------------------------------------------------------------ material.gltf


def test_material_gltf_round_trips_through_pygltflib(plain_run):
    pygltflib = pytest.importorskip("pygltflib")
    gltf = pygltflib.GLTF2().load(str(plain_run / "material.gltf"))
    assert gltf.asset.version == "2.0"
    prim = gltf.meshes[0].primitives[0]
    acc = gltf.accessors
    assert acc[prim.attributes.POSITION].count == 4 and acc[prim.attributes.NORMAL].count == 4
    assert acc[prim.attributes.TEXCOORD_0].count == 4 and acc[prim.indices].count == 6

    def array(index, dtype, width):
        view = gltf.bufferViews[acc[index].bufferView]
        blob = gltf.get_data_from_buffer_uri(gltf.buffers[view.buffer].uri)
        data = blob[view.byteOffset : view.byteOffset + view.byteLength]
        return np.frombuffer(data, dtype).reshape(-1, width)

    pos = array(prim.attributes.POSITION, "<f4", 3)
    uv = array(prim.attributes.TEXCOORD_0, "<f4", 2)
    normals = array(prim.attributes.NORMAL, "<f4", 3)
    tris = array(prim.indices, "<u2", 3)
    assert uv.min() == 0.0 and uv.max() == 1.0 and len(np.unique(uv, axis=0)) == 4
    assert np.allclose(normals, [0, 0, 1])
    png = cv2.imread(str(plain_run / "texture.png"))
    extent = pos.max(axis=0) - pos.min(axis=0)
    assert extent[0] / extent[1] == pytest.approx(png.shape[1] / png.shape[0], rel=0.02)
    assert max(extent[:2]) == pytest.approx(1.0)  # no physical size known: the longer side 1 m
    assert np.allclose(acc[prim.attributes.POSITION].min, pos.min(axis=0))
    # uv (0, 0), the image's top-left, at the top-left vertex; triangles face +z
    assert np.allclose(pos[np.argmin(uv.sum(axis=1))][:2], [-extent[0] / 2, extent[1] / 2])
    for a, b, c in tris:
        assert np.cross(pos[b] - pos[a], pos[c] - pos[a])[2] > 0
    material = gltf.materials[prim.material]
    pbr = material.pbrMetallicRoughness
    assert pbr.metallicFactor == 0 and pbr.roughnessFactor == 1
    image = gltf.images[gltf.textures[pbr.baseColorTexture.index].source]
    assert image.uri == "texture.png" and (plain_run / image.uri).is_file()


def test_gltf_uses_the_physical_size_when_known(tmp_path, registry):
    cap = make_capture(tmp_path / "cap", extra={"metadata": {"material_size_m": [0.2, 0.15]}})
    doc = json.loads((run(tmp_path, registry, cap) / "material.gltf").read_text())
    assert doc["accessors"][0]["max"] == pytest.approx([0.1, 0.075, 0.0])


# ------------------------------------------------------------------------ 16-bit


def test_sixteen_bit_frames_give_a_sixteen_bit_texture(tmp_path, registry):
    out = run(tmp_path, registry, make_capture(tmp_path / "cap", dtype=np.uint16))
    png = cv2.imread(str(out / "texture.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and len(np.unique(png)) > 1000  # not 8-bit values scaled up
    exr = read_exr(out / "texture.exr")
    assert np.abs(exr - srgb_to_linear(png / 65535.0)).max() < 1e-6


# ------------------------------------------------------------------------ power of two, tileable


def test_nearest_power_of_two():
    assert [finish.nearest_power_of_two(n) for n in (1, 2, 3, 90, 120, 181, 182, 5000)] == [
        1,
        2,
        4,
        64,
        128,
        128,
        256,
        4096,
    ]
    assert finish.nearest_power_of_two(5000, maximum=4096) == 4096


@pytest.mark.parametrize("reprojector", ["reprojector.warp", "reprojector.opencl"])
def test_power_of_two_and_tileable(tmp_path, registry, reprojector):
    cap = make_capture(tmp_path / "cap")
    plain = run(tmp_path, registry, cap, "plain", reproject=reprojector)
    out = run(
        tmp_path,
        registry,
        cap,
        "pot",
        reproject=reprojector,
        power_of_two=True,
        tileable=True,
        tile_band=0.125,
    )
    tex = cv2.imread(str(out / "texture.png")).astype(float)
    assert tex.shape[:2] == (64, 128)  # 90 -> 64, 120 -> 128
    tiled = cv2.imread(str(out / "texture_tileable.png")).astype(float)
    assert tiled.shape == tex.shape
    assert np.abs(tiled[:, 0] - tiled[:, -1]).max() <= 1  # the seams meet (within rounding)
    assert np.abs(tiled[0] - tiled[-1]).max() <= 1
    assert np.abs(tex[:, 0] - tex[:, -1]).mean() > 10  # ... which the texture's do not
    assert np.array_equal(tiled[8:-8, 16:-16], tex[8:-8, 16:-16])  # outside the bands: as is
    # the quad keeps the material's 4:3 although the picture is 2:1
    doc = json.loads((out / "material.gltf").read_text())
    assert doc["accessors"][0]["max"][0] / doc["accessors"][0]["max"][1] == pytest.approx(4 / 3)
    manifest = json.loads((out / "report.json").read_text())["outputs"]
    assert "texture_tileable.png" in manifest
    assert cv2.imread(str(plain / "texture.png")).shape[:2] == (90, 120)


def test_tileable_cross_fade():
    rng = np.random.default_rng(0)
    tex = rng.uniform(0, 1, (40, 60, 3)).astype(np.float32)
    out = finish.tileable(tex, 0.1)  # bands of 6 columns, 4 rows
    assert np.allclose(out[:, 0], out[:, -1]) and np.allclose(out[0], out[-1])
    assert np.array_equal(out[4:-4, 6:-6], tex[4:-4, 6:-6])
    mid = tex[10, 0] * 0.5 + tex[10, -1] * 0.5
    assert np.allclose(out[10, 0], mid, atol=1e-6)


# ------------------------------------------------------------------------ preview


def test_preview_is_refused_without_a_previewer(monkeypatch):
    monkeypatch.setattr(products.importlib_metadata, "entry_points", lambda group: [])
    with pytest.raises(products.DifftexError, match="no previewer is installed"):
        products.load_previewer()


@pytest.mark.slow
def test_preview_renders_the_material(tmp_path, registry):
    out = run(
        tmp_path, registry, make_capture(tmp_path / "cap"), previewer=products.load_previewer()
    )
    preview = cv2.imread(str(out / "preview.png"))
    assert preview.shape[1] == 256 and preview.std() > 5
    assert "preview.png" in json.loads((out / "report.json").read_text())["outputs"]
    tex = cv2.imread(str(out / "texture.png")).astype(float)
    lit = preview[preview.max(axis=2) > 0].astype(float)
    assert 0.3 < lit.shape[0] / preview[..., 0].size < 0.9  # the quad fills most of the view
    assert np.abs(lit.mean(0) - tex.reshape(-1, 3).mean(0)).max() < 60  # a grey-ish material


def test_preview_shows_the_texture_the_right_way_round():
    from difftex.simulator.preview import render_preview

    tex = np.full((90, 120, 3), 0.05, np.float32)
    tex[:45, :60, 2] = tex[:45, 60:, 0] = tex[45:, :60, 1] = 0.8  # BGR: red, blue / green, grey
    tex[45:, 60:] = 0.5
    picture = render_preview(tex, (0.2, 0.15))
    assert picture.shape == (192, 256, 3) and picture.dtype == np.float32
    # image quadrants around the quad's: the nearer (bottom) edge is wider in perspective
    patches = {
        "red": picture[50:70, 70:90],
        "blue": picture[50:70, 165:185],
        "green": picture[130:150, 65:85],
        "grey": picture[130:150, 170:190],
    }
    dominant = {name: int(np.argmax(p.reshape(-1, 3).mean(0))) for name, p in patches.items()}
    assert dominant["red"] == 2 and dominant["blue"] == 0 and dominant["green"] == 1
    grey = patches["grey"].reshape(-1, 3).mean(0)
    assert grey.max() - grey.min() < 0.05 and grey.min() > 0.3
