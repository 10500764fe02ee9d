"""The simulated capture rig: exactness of the truth, conventions, determinism, statistics."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from difftex.capture import open_capture
from difftex.errors import YamlError
from difftex.simulator import load_scene
from difftex.simulator import mitsuba_render as mr
from difftex.simulator.diffuse import diffuse_pass
from difftex.simulator.environment import EnvironmentSpec, irradiance, radiance_map
from difftex.simulator.geometry import (
    Intrinsics,
    apply_homography,
    look_at,
    matrix_to_rotvec,
    pixel_rays,
    quaternion_to_matrix,
)
from difftex.simulator.rig import prepare
from difftex.simulator.scene import ImuSpec, builtin_scene_path
from difftex.simulator.sensor import Sensor
from difftex.simulator.testing import make_capture
from difftex.simulator.trajectory import ImuModel

#: the Mitsuba variant: its users render (tests/conftest.py marks them ``render``)
RENDER_FIXTURES = {"variant"}


@pytest.fixture(scope="module")
def variant():
    return mr.choose_variant("auto")


def _tiny_setup(name="studio", **values):
    vals = {"camera.width": 40, "camera.height": 30, "trajectory.frames": 3}
    vals.update(values)
    return prepare(load_scene(builtin_scene_path(name), values=vals))


def _renderer(setup, variant, material_bsdf, base_bsdf):
    """A renderer of the setup's scene with the given material and base BSDFs."""
    s, m = setup.scene, setup.scene.material
    scene = mr.scene_dict(
        mr.mitsuba(variant),
        setup.env,
        s.environment.rotation_deg,
        m.size_m,
        m.thickness_m,
        s.base.size_m,
        material_bsdf,
        base_bsdf,
    )
    return mr.Renderer(variant, scene)


def _diffuse_renderer(setup, variant):
    mi = mr.mitsuba(variant)
    return _renderer(
        setup,
        variant,
        mr.diffuse_bsdf(mi, setup.flat.albedo),
        mr.diffuse_bsdf(mi, constant=setup.flat.base_albedo),
    )


def test_analytic_diffuse_agrees_with_mitsuba_within_mc_error(variant):
    # an asymmetric texture and an off-centre principal point catch flips and offsets
    setup = _tiny_setup(
        **{"material.albedo": {"generator": "wood"}, "camera.cx": 17.0, "camera.cy": 16.5}
    )
    r = _diffuse_renderer(setup, variant)
    for i in (0, 2):
        pose = setup.planned[i].pose
        a = r.render(setup.intr, pose, 384, 1)
        b = r.render(setup.intr, pose, 384, 2)
        analytic, _ = diffuse_pass(setup.flat, setup.intr, pose, ss=8)
        mc_rms = np.sqrt(np.mean((a - b) ** 2) / 2)
        err = np.sqrt(np.mean((0.5 * (a + b) - analytic) ** 2))
        # the mean of two renders has MC rms error mc_rms / sqrt(2)
        assert err < 1.3 * mc_rms / math.sqrt(2) + 1e-4, (i, err, mc_rms)
        bias = abs(float((0.5 * (a + b)).mean() / analytic.mean()) - 1)
        assert bias < 0.004, bias


def test_coat_strength_above_one_scales_the_specular_pass(variant):
    """A coat's ``strength`` above 1 (the families draw up to 1.2) renders: Mitsuba refuses an
    RGB reflectance above 1, and the uniform spectrum used instead scales the specular pass
    linearly (same samples: 1.2 x the pass at strength 1, to float rounding)."""
    setup = _tiny_setup()
    mi = mr.mitsuba(variant)
    black = mr.diffuse_bsdf(mi, constant=[0.0, 0.0, 0.0])
    images = {}
    for strength in (1.0, 1.2):
        spec = dataclasses.replace(setup.scene.material.specular, strength=strength)
        renderer = _renderer(setup, variant, mr.specular_bsdf(mi, spec), black)
        images[strength] = renderer.render(setup.intr, setup.planned[0].pose, 16, 3)
    assert images[1.0].mean() > 1e-4  # the coat reflects something here
    np.testing.assert_allclose(images[1.2], 1.2 * images[1.0], rtol=1e-4, atol=1e-7)


def test_irradiance_closed_forms():
    # CIE overcast: E = integral Lz (1 + 2 cos t) / 3 cos t dOmega = 7 pi Lz / 9 (per channel)
    env = radiance_map(EnvironmentSpec(type="overcast", resolution=1024, zenith_radiance=2.0))
    e = irradiance(env)
    expected = 7 * math.pi * 2.0 / 9 * np.array([0.97, 1.0, 1.04])
    np.testing.assert_allclose(e, expected, rtol=2e-3)
    const = np.full((256, 512, 3), 0.7, np.float32)
    np.testing.assert_allclose(irradiance(const), math.pi * 0.7, rtol=1e-4)


@pytest.mark.parametrize("env_type", ["studio", "sun"])
def test_irradiance_agrees_with_mitsuba_white_plane(variant, env_type):
    spec = EnvironmentSpec(
        type=env_type,
        resolution=1024 if env_type == "studio" else 2048,
        rotation_deg=33.0,
        sun_elevation_deg=40.0,
    )
    env = radiance_map(spec)
    e = irradiance(env)
    mi = mr.mitsuba(variant)
    white = mr.diffuse_bsdf(mi, constant=[1.0, 1.0, 1.0])
    r = mr.Renderer(
        variant, mr.scene_dict(mi, env, spec.rotation_deg, (0.2, 0.15), 0.0005, 20.0, white, white)
    )
    intr = Intrinsics.from_fov(8, 6, 20.0)
    pose = look_at([0.03, -0.02, 0.5], [0.0, 0.0, 0.0], [0, 1, 0])
    img = r.render(intr, pose, 4096, 3)
    np.testing.assert_allclose(img.reshape(-1, 3).mean(axis=0), e / math.pi, rtol=0.01)


def test_mitsuba_camera_matches_opencv_pinhole(variant):
    r = mr.Renderer(variant, {"type": "scene"})
    intr = Intrinsics(64, 48, 60.0, 60.0, 30.2, 25.7)
    pose = look_at([0.1, -0.3, 0.4], [0.01, 0.02, 0.0], [0, 1, 0], 0.3)
    for x, y in [(0, 0), (63, 0), (10, 40), (30.2, 25.7), (63, 47)]:
        dm = r.ray(intr, pose, x, y)
        dp = pixel_rays(intr, pose, np.array(x, float), np.array(y, float))
        np.testing.assert_allclose(dm, dp / np.linalg.norm(dp), atol=1e-6)


def test_capture_loads_with_truth(sim_capture):
    cap = open_capture(sim_capture)
    assert len(cap.frames) == 13 and cap.width == 320 and cap.height == 240
    assert cap.truth is not None and len(cap.truth.homographies) == 13
    np.testing.assert_allclose(cap.truth.homographies[0], np.eye(3), atol=1e-9)
    for key in ("diffuse_reference", "diffuse_texture", "albedo"):
        img = cap.truth.load(key)
        assert img is not None and img.dtype == np.float32
    assert cap.truth.load("diffuse_reference").shape == (240, 320, 3)
    meta = cap.metadata
    assert meta["variant"] in ("scalar_rgb", "llvm_ad_rgb")
    assert meta["sensor"]["bit_depth"] == 8 and meta["sensor"]["tone_curve"] == "srgb"
    assert meta["sensor"]["read_noise"] > 0 and meta["sensor"]["shot_noise"] > 0
    times = [f.time for f in cap.frames]
    assert times == sorted(times) and times[0] == 0.0


def _truth_yaml(directory):
    import yaml

    return yaml.safe_load((directory / "ground_truth" / "truth.yaml").read_text())


def test_homographies_reproject_corners_and_diffuse(sim_capture):
    cap = open_capture(sim_capture)
    truth = _truth_yaml(sim_capture)
    corners_ref = np.array(truth["material_corners"])
    k = cap.camera.matrix()
    setup = prepare(
        load_scene(
            builtin_scene_path("studio"),
            values={"camera.width": 320, "camera.height": 240, "trajectory.frames": 12},
        )
    )
    ref_diffuse, cover = diffuse_pass(setup.flat, setup.intr, setup.planned[0].pose, 2)
    inner = cv2.erode((cover > 0.999).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    w, h = truth["material_size_m"]
    world = np.array(
        [[-w / 2, h / 2, 0, 1], [w / 2, h / 2, 0, 1], [w / 2, -h / 2, 0, 1], [-w / 2, -h / 2, 0, 1]]
    )
    for i, frame in enumerate(truth["frames"]):
        c2w = np.array(frame["camera_to_world"])
        pc = (np.linalg.inv(c2w) @ world.T).T[:, :3]
        px = (pc @ k.T)[:, :2] / (pc @ k.T)[:, 2:]
        mapped = apply_homography(np.array(frame["homography"]), px)
        assert np.abs(mapped - corners_ref).max() < 0.05, i
        if i == 0:
            continue
        diffuse, _ = diffuse_pass(setup.flat, setup.intr, setup.planned[i].pose, 2)
        hom = np.array(frame["homography"])
        # oblique, distant frames resolve less than the reference: compare at a 1-px blur,
        # where a 0.5 px misregistration would drop the NCC to about 0.993
        ref_blur = cv2.GaussianBlur(ref_diffuse, (0, 0), 1.0)[inner].ravel()
        nccs = []
        for shift in (0.0, 0.5):
            h = np.array([[1, 0, shift], [0, 1, 0], [0, 0, 1.0]]) @ hom
            warped = cv2.warpPerspective(diffuse, h, (320, 240), flags=cv2.INTER_LINEAR)
            nccs.append(
                np.corrcoef(cv2.GaussianBlur(warped, (0, 0), 1.0)[inner].ravel(), ref_blur)[0, 1]
            )
        assert nccs[0] > 0.995 and nccs[1] < nccs[0], (i, nccs)


def linear_light_warp(texture_u8: np.ndarray, h: np.ndarray, size, ss: int = 4) -> np.ndarray:
    """Warp an sRGB image as a camera would see it: in linear light, area-averaged over each
    output pixel (ss x ss sub-pixels), then re-encoded; returns 8-bit-scale floats."""
    from difftex.simulator.colour import linear_to_srgb, srgb_to_linear

    s = np.array([[ss, 0, 0.5 * ss - 0.5], [0, ss, 0.5 * ss - 0.5], [0, 0, 1.0]])
    lin = srgb_to_linear(texture_u8 / 255.0).astype(np.float32)
    big = cv2.warpPerspective(lin, s @ h, (size[0] * ss, size[1] * ss), flags=cv2.INTER_LINEAR)
    small = cv2.resize(big, size, interpolation=cv2.INTER_AREA)
    return np.rint(linear_to_srgb(small) * 255).astype(np.float32)


def test_texture_warped_by_corners_reproduces_diffuse_reference(sim_capture):
    truth = _truth_yaml(sim_capture)
    gt = sim_capture / "ground_truth"
    tex = cv2.imread(str(gt / "diffuse_texture.png"))
    ref = cv2.imread(str(gt / "diffuse_reference.png")).astype(np.float32)
    mask = cv2.imread(str(gt / "material_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    th, tw = tex.shape[:2]
    assert [tw, th] == truth["texture_size_px"]
    src = np.float32([[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]])
    h = cv2.getPerspectiveTransform(src, np.float32(truth["material_corners"]))
    np.testing.assert_allclose(h / h[2, 2], np.array(truth["texture_to_reference"]), atol=1e-6)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert inner.sum() > 0.2 * mask.size
    size = (ref.shape[1], ref.shape[0])
    mse = float(np.mean((linear_light_warp(tex, h, size)[inner] - ref[inner]) ** 2))
    assert mse < 0.5, mse
    # a plain encoded-space bilinear warp differs only at the (band-limited) edges
    plain = cv2.warpPerspective(tex.astype(np.float32), h, size, flags=cv2.INTER_LINEAR)
    assert float(np.mean((plain[inner] - ref[inner]) ** 2)) < 1.5
    # and half a pixel of misregistration would show
    shifted = np.array([[1, 0, 0.5], [0, 1, 0], [0, 0, 1.0]]) @ h
    assert float(np.mean((linear_light_warp(tex, shifted, size)[inner] - ref[inner]) ** 2)) > 2


def test_orientation_convention_points_back_camera_at_sample(sim_capture):
    truth = _truth_yaml(sim_capture)
    cap = open_capture(sim_capture)
    for i, frame in enumerate(truth["frames"]):
        r = quaternion_to_matrix(frame["orientation_true"])
        c2w = np.array(frame["camera_to_world"])
        towards_camera = r @ [0, 0, 1]
        # the camera looks along device -z, i.e. along the OpenCV +z axis of camera_to_world
        np.testing.assert_allclose(-towards_camera, c2w[:3, 2], atol=1e-9)
        # image right = device x
        np.testing.assert_allclose(r @ [1, 0, 0], c2w[:3, 0], atol=1e-9)
        reported = quaternion_to_matrix(cap.frames[i].orientation)
        assert np.degrees(np.linalg.norm(matrix_to_rotvec(reported @ r.T))) < 5.0
    ref = quaternion_to_matrix(truth["frames"][0]["orientation_true"])
    assert (ref @ [0, 0, 1])[2] > math.cos(math.radians(5))  # nearly parallel above
    elevations = [f["elevation_deg"] for f in truth["frames"][1:]]
    assert min(elevations) >= 35 - 1e-6 and max(elevations) <= 80 + 1e-6


def test_imu_noise_matches_configured_sigma():
    rng = np.random.default_rng(5)
    model = ImuModel.from_spec(ImuSpec(noise_deg=1.5, yaw_bias_deg=0, drift_deg_per_min=0), rng)
    errs = []
    for _ in range(3000):
        r_true = quaternion_to_matrix(rng.normal(size=4))
        errs.append(matrix_to_rotvec(model.reported(r_true, 10.0, rng) @ r_true.T))
    std = np.degrees(np.std(errs, axis=0))
    # per-axis std estimate from 3000 samples: relative sampling error ~1.3 %
    np.testing.assert_allclose(std, 1.5, rtol=0.06)
    np.testing.assert_allclose(np.degrees(np.mean(errs, axis=0)), 0, atol=0.1)


def test_imu_bias_and_drift():
    rng = np.random.default_rng(1)
    model = ImuModel.from_spec(ImuSpec(noise_deg=0, yaw_bias_deg=4.0, drift_deg_per_min=3.0), rng)
    r_true = quaternion_to_matrix([0.9, 0.1, -0.3, 0.2])
    err0 = matrix_to_rotvec(model.reported(r_true, 0.0, rng) @ r_true.T)
    np.testing.assert_allclose(np.degrees(err0), [0, 0, 4.0], atol=1e-9)
    bias_inv = quaternion_to_matrix([math.cos(math.radians(2)), 0, 0, -math.sin(math.radians(2))])
    drift = matrix_to_rotvec(bias_inv @ model.reported(r_true, 40.0, rng) @ r_true.T)
    assert np.degrees(np.linalg.norm(drift)) == pytest.approx(3.0 * 40 / 60, rel=1e-6)


def test_sensor_noise_statistics():
    sensor = Sensor(exposure=1.0, read_noise=0.01, shot_noise=0.001, bit_depth=16)
    rng = np.random.default_rng(0)
    for level in (0.05, 0.3):
        flat = np.full((200, 200, 3), level, np.float64)
        stored = sensor.record(flat, rng).astype(np.float64) / 65535
        from difftex.simulator.colour import srgb_to_linear

        lin = srgb_to_linear(stored)
        assert np.std(lin) == pytest.approx(math.sqrt(0.001 * level + 0.01**2), rel=0.03)
        assert np.mean(lin) == pytest.approx(level, abs=2e-3)


@pytest.mark.slow
def test_specular_pass_nonnegative_and_sun_clips(variant, tmp_path):
    setup = _tiny_setup("sun_clipped", **{"camera.width": 96, "camera.height": 72})
    from difftex.simulator.rig import specular_renderer

    r = specular_renderer(setup, variant)
    peak = 0.0
    for i, planned in enumerate(setup.planned):
        spec = r.render(setup.intr, planned.pose, 8, i)
        assert np.all(np.isfinite(spec)) and spec.min() >= 0.0
        peak = max(peak, float(spec.max()))
    assert peak > 0
    cap_dir = make_capture(
        tmp_path / "sun",
        "sun_clipped",
        camera__width=160,
        camera__height=120,
        trajectory__frames=30,
    )
    truth = _truth_yaml(cap_dir)
    assert max(f["clipped_fraction"] for f in truth["frames"]) > 0.002
    frames = [cv2.imread(str(p)) for p in sorted((cap_dir / "frames").glob("*.png"))]
    assert sum(int((f == 255).all(axis=2).sum()) for f in frames) > 50


def test_sun_highlight_where_the_mirror_reflection_predicts(variant, tmp_path):
    # bearing 100 + rotation 50 = 150 degrees; a high sun puts its mirror image near the centre
    cap_dir = make_capture(
        tmp_path / "hl",
        "sun_clipped",
        camera__width=160,
        camera__height=120,
        trajectory__frames=0,
        render__spp=16,
        sets={
            "environment.sun_elevation_deg": 78.0,
            "environment.sun_azimuth_deg": 100.0,
            "environment.rotation_deg": 50.0,
            "material.specular.roughness": 0.03,
        },
    )
    truth = _truth_yaml(cap_dir)
    hl = truth["highlight"]
    light = np.array(hl["light_direction"])
    assert math.degrees(math.atan2(light[0], light[1])) % 360 == pytest.approx(150, abs=0.3)
    assert hl["on_material"] and hl["reference_pixel"] is not None
    frame = cv2.imread(str(cap_dir / "frames" / "0000.png")).astype(np.float32).sum(axis=2)
    clipped = np.argwhere(frame >= 3 * 254)
    centre = clipped.mean(axis=0)[::-1]
    assert len(clipped) > 3
    assert np.linalg.norm(centre - np.array(hl["reference_pixel"])) < 2.0


@pytest.mark.render
def test_same_seed_same_bytes_and_seed_matters(tmp_path):
    small = dict(camera__width=96, camera__height=72, trajectory__frames=2, render__spp=2)
    a = make_capture(tmp_path / "a", "studio", **small)
    b = make_capture(tmp_path / "b", "studio", **small)
    c = make_capture(tmp_path / "c", "studio", seed=2, **small)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) >= 8
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "frames/0001.png").read_bytes() != (c / "frames/0001.png").read_bytes()


@pytest.mark.render
def test_exposure_jitter_scales_frames_and_keeps_the_truth(tmp_path):
    """camera.exposure_jitter / white_balance_jitter: frame i is frame i of the locked capture
    times its recorded gain (linear, per channel); the reference and the diffuse truth are
    unchanged."""
    from difftex.simulator.colour import srgb_to_linear

    small = dict(camera__width=96, camera__height=72, trajectory__frames=3, render__spp=2)
    clean = make_capture(tmp_path / "clean", "studio", **small)
    jit = make_capture(
        tmp_path / "jit",
        "studio",
        camera__exposure_jitter=0.1,
        camera__white_balance_jitter=0.03,
        **small,
    )
    truth = _truth_yaml(jit)
    gains = np.array([f["exposure_gain_rgb"] for f in truth["frames"]])
    assert np.all(gains[0] == 1.0) and np.all(np.abs(np.log(gains[1:])) < 0.6)
    assert np.abs(gains[1:] - 1).max() > 0.03
    assert np.all([f["exposure_gain_rgb"] == [1.0, 1.0, 1.0] for f in _truth_yaml(clean)["frames"]])
    for rel in (
        "frames/0000.png",
        "ground_truth/diffuse_reference.png",
        "ground_truth/diffuse_texture.png",
    ):
        assert (clean / rel).read_bytes() == (jit / rel).read_bytes(), rel
    for i in (1, 2, 3):
        a = srgb_to_linear(cv2.imread(str(clean / f"frames/{i:04d}.png"))[..., ::-1] / 255.0)
        b = srgb_to_linear(cv2.imread(str(jit / f"frames/{i:04d}.png"))[..., ::-1] / 255.0)
        for c in range(3):
            use = (a[..., c] > 0.03) & (a[..., c] < 0.8) & (b[..., c] < 0.95)
            ratio = float(np.median(b[..., c][use] / a[..., c][use]))
            assert ratio == pytest.approx(gains[i, c], rel=0.01), (i, c)
    meta = open_capture(jit).metadata["sensor"]
    assert meta["exposure_jitter"] == 0.1 and meta["white_balance_jitter"] == 0.03
    with pytest.raises(YamlError, match="exposure_jitter"):
        load_scene(builtin_scene_path("studio"), values={"camera.exposure_jitter": -0.1})


def test_specular_floor_takes_the_least_specular_through_the_true_warp():
    """Frame A (identity) carries 5 everywhere; frame B, shifted 10 px right onto the
    reference, carries 1 in its columns < 20 and 9 elsewhere. The floor is 1 exactly where B's
    dim columns land (10..29, not -10..9: the warp's direction), 5 where only A sees the
    pixel or B is brighter, 9 where only B does, 0 where no frame does."""
    from difftex.simulator.floor import SpecularFloor

    floor = SpecularFloor(20, 60, denoise_px=0)
    floor.add(np.full((20, 40, 3), 5.0, np.float32), np.eye(3))
    b = np.full((20, 40, 3), 9.0, np.float32)
    b[:, :20] = 1.0
    floor.add(b, np.array([[1.0, 0, 10], [0, 1, 0], [0, 0, 1]]))
    got = floor.result()[10, :, 0]
    np.testing.assert_allclose(got[10:29], 1.0)
    np.testing.assert_allclose(got[:10], 5.0)
    np.testing.assert_allclose(got[31:40], 5.0)
    np.testing.assert_allclose(got[41:49], 9.0)  # only B: A ends at column 39
    np.testing.assert_allclose(got[50:], 0.0)  # B's last column lands on 49


def test_floor_reference_lies_between_the_truth_and_every_frame(sim_capture):
    """diffuse_floor_reference = diffuse_reference + the least specular any frame recorded:
    never below the truth, and the per-pixel minimum of the recorded frames (through the true
    homographies) lies on it up to the minimum's noise bias, never far above it."""
    from difftex import metrics
    from difftex.simulator.colour import srgb_to_linear

    cap = open_capture(sim_capture)
    truth = _truth_yaml(sim_capture)
    assert truth["diffuse_floor_reference"] == "diffuse_floor_reference.png"
    t = cap.truth.load("diffuse_reference")
    f = cap.truth.load("diffuse_floor_reference")
    mask = metrics.quad_mask(t.shape, cap.truth.material_corners, erode_px=3)
    gap = (metrics.to_levels(f) - metrics.to_levels(t))[mask]
    assert gap.min() >= -0.5 and gap.mean() > 0.3  # studio: the softboxes' coat glare
    # the same floor in texture space (studio has no vignetting: the same levels on average)
    tt, ft = cap.truth.load("diffuse_texture"), cap.truth.load("diffuse_floor_texture")
    assert ft.shape == tt.shape
    gap_tex = metrics.to_levels(ft) - metrics.to_levels(tt)
    assert gap_tex.min() >= -0.5
    np.testing.assert_allclose(gap_tex.mean(axis=(0, 1)), gap.mean(axis=0), atol=0.3)
    lowest = np.full(t.shape, np.inf, np.float32)
    for i, h in enumerate(cap.truth.homographies):
        lin = srgb_to_linear(cap.load(i))
        warped = cv2.warpPerspective(
            lin,
            np.asarray(h),
            (cap.width, cap.height),
            flags=cv2.INTER_LINEAR,
            borderValue=(np.inf,) * 3,
        )
        lowest = np.minimum(lowest, warped)
    floor_lin = srgb_to_linear(f)
    sigma = math.sqrt(
        cap.metadata["sensor"]["read_noise"] ** 2 + cap.metadata["sensor"]["shot_noise"] * 0.2
    )
    excess = ((lowest - floor_lin) / sigma)[mask]
    excess = excess[np.isfinite(excess)]
    # the minimum keeps some noise bias (measured -0.4 sd; without the floor, against the
    # truth itself, the same median reads +0.2)
    assert -1.5 < float(np.median(excess)) < 0.0
    assert float(np.quantile(excess, 0.95)) < 2.0
