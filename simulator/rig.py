"""The capture rig: a validated scene -> a capture directory with ground truth.

Order of work: plan the trajectory, build textures and the environment, render the reference
(analytic diffuse + Mitsuba specular), lock the exposure from it, then stream the other frames to
disk. Randomness comes only from ``scene.seed`` through independent named streams, so the same
scene gives the same bytes (on the same Mitsuba variant).
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from difftex.imageio import write_atomic

from . import mitsuba_render
from .colour import linear_to_srgb, srgb_to_linear
from .diffuse import FlatScene, diffuse_pass, texture_radiance
from .environment import brightest_direction, irradiance, radiance_map, sun_direction
from .floor import SpecularFloor
from .geometry import (
    Intrinsics,
    apply_homography,
    material_corners_world,
    matrix_to_quaternion,
    plane_homography,
    project,
    texture_to_plane,
)
from .scene import Scene
from .sensor import Sensor, exposure_gains
from .textures import TextureSpec, albedo, grey_map
from .trajectory import ImuModel, imu_orientations, plan_trajectory, reference_distance

#: texels per reference pixel when texture_px is automatic: slightly coarser than the reference
#: sees, so every frame sees the texture magnified or 1:1 (a band-limited truth)
TEXELS_PER_REFERENCE_PIXEL = 0.75
_STREAMS = {"trajectory": 1, "imu": 2, "noise": 3, "render": 4, "drift": 5, "exposure": 6}


def code_version() -> str:
    """Simulator version string: the package version plus a digest of its source files."""
    from . import SIMULATOR_VERSION

    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return f"{SIMULATOR_VERSION}+{h.hexdigest()[:12]}"


def rng_for(scene: Scene, stream: str, *extra: int) -> np.random.Generator:
    return np.random.default_rng([scene.seed, _STREAMS[stream], *extra])


def intrinsics(scene: Scene) -> Intrinsics:
    c = scene.camera
    if c.fx is None:
        intr = Intrinsics.from_fov(c.width, c.height, c.fov_deg)
    else:
        intr = Intrinsics(c.width, c.height, c.fx, c.fx, c.width / 2 - 0.5, c.height / 2 - 0.5)
    if c.cx is not None or c.cy is not None:
        intr = Intrinsics(
            intr.width,
            intr.height,
            intr.fx,
            intr.fy,
            intr.cx if c.cx is None else c.cx,
            intr.cy if c.cy is None else c.cy,
        )
    return intr


def texture_size(scene: Scene, intr: Intrinsics) -> tuple[int, int]:
    m = scene.material
    if m.texture_px is not None:
        return tuple(m.texture_px)
    px_per_m = intr.fx / reference_distance(intr, m.size_m, scene.trajectory.reference_fill)
    k = px_per_m * TEXELS_PER_REFERENCE_PIXEL
    return max(8, int(round(m.size_m[0] * k))), max(8, int(round(m.size_m[1] * k)))


@dataclass
class Textures:
    albedo_srgb: np.ndarray  # uint8 RGB, texture space
    albedo: np.ndarray  # linear float32
    roughness: np.ndarray | None  # per-texel maps for the Mitsuba BSDF, or None
    strength: np.ndarray | None
    plate: np.ndarray | None  # linear base plate print


def build_textures(scene: Scene, shape_wh) -> Textures:
    m = scene.material
    tw, th = shape_wh
    shape = (th, tw)
    srgb, lin = albedo(m.albedo, shape, m.size_m, scene.seed)
    roughness = strength = None
    split_col = tw
    if m.second is not None:
        split_col = int(round(m.second.split * tw))
        srgb2, lin2 = albedo(m.second.albedo, shape, m.size_m, scene.seed + 7919)
        srgb[:, split_col:] = srgb2[:, split_col:]
        lin[:, split_col:] = lin2[:, split_col:]
    if m.second is not None or m.specular.roughness_map is not None:
        parts = [(m.specular, slice(0, split_col))]
        if m.second is not None:
            parts.append((m.second.specular, slice(split_col, tw)))
        roughness = np.empty(shape, np.float32)
        strength = np.empty(shape, np.float32)
        for k, (spec, cols) in enumerate(parts):
            if spec.roughness_map is not None:
                full = grey_map(
                    spec.roughness_map,
                    shape,
                    m.size_m,
                    scene.seed + 31 * (k + 1),
                    *spec.roughness_range,
                )
                roughness[:, cols] = full[:, cols]
            else:
                roughness[:, cols] = spec.roughness
            strength[:, cols] = spec.strength
    plate = None
    b = scene.base
    if b.pattern is not None:
        spec = b.pattern
        if not spec.colors:
            spec = TextureSpec(**{**spec.__dict__, "colors": [list(b.albedo), [0.08, 0.08, 0.1]]})
        k = tw / m.size_m[0]
        pshape = (max(8, int(round(b.plate_m[1] * k))), max(8, int(round(b.plate_m[0] * k))))
        _, plate = albedo(spec, pshape, b.plate_m, scene.seed + 104729)
    return Textures(srgb, lin, roughness, strength, plate)


def _mirror_point(centre: np.ndarray, light: np.ndarray) -> np.ndarray | None:
    """Where on z = 0 a camera at ``centre`` sees the mirror reflection of direction ``light``."""
    if light[2] <= 1e-6 or centre[2] <= 0:
        return None
    mirrored = centre * np.array([1.0, 1.0, -1.0])
    return mirrored + (centre[2] / light[2]) * light


def _yaml_bytes(data) -> bytes:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100).encode()


def _floats(a, digits=10):
    return [round(float(v), digits) for v in np.ravel(a)]


def _matrix(m, digits=10):
    return [_floats(row, digits) for row in np.asarray(m)]


@dataclass
class SimulationResult:
    directory: Path
    variant: str
    seconds: float
    seconds_per_frame: float
    frames: int
    timings: dict = field(default_factory=dict)


@dataclass
class Setup:
    """Everything a scene resolves to before rendering (also used by tests)."""

    scene: Scene
    intr: Intrinsics
    planned: list
    texture_wh: tuple[int, int]
    textures: Textures
    env: np.ndarray
    irradiance: np.ndarray
    flat: FlatScene


def prepare(scene: Scene) -> Setup:
    intr = intrinsics(scene)
    m = scene.material
    planned = plan_trajectory(scene.trajectory, intr, m.size_m, rng_for(scene, "trajectory"))
    tex_wh = texture_size(scene, intr)
    tex = build_textures(scene, tex_wh)
    env = radiance_map(scene.environment)
    e_rgb = irradiance(env)
    flat = FlatScene(
        m.size_m,
        m.thickness_m,
        tex.albedo,
        srgb_to_linear(np.asarray(scene.base.albedo)).astype(np.float32),
        scene.base.size_m,
        e_rgb,
        tex.plate,
        scene.base.plate_m,
    )
    return Setup(scene, intr, planned, tex_wh, tex, env, e_rgb, flat)


def specular_renderer(setup: Setup, variant: str) -> mitsuba_render.Renderer:
    scene, m = setup.scene, setup.scene.material
    mi = mitsuba_render.mitsuba(variant)
    return mitsuba_render.Renderer(
        variant,
        mitsuba_render.scene_dict(
            mi,
            setup.env,
            scene.environment.rotation_deg,
            m.size_m,
            m.thickness_m,
            scene.base.size_m,
            mitsuba_render.specular_bsdf(
                mi, m.specular, setup.textures.roughness, setup.textures.strength
            ),
            mitsuba_render.specular_bsdf(mi, scene.base.specular),
            scene.render.max_depth,
        ),
    )


def _highlight(setup: Setup, light: np.ndarray) -> dict:
    """Where the reference sees the mirror reflection of the main light (sun or key light)."""
    intr, pose, size = setup.intr, setup.planned[0].pose, setup.scene.material.size_m
    info = {"light_direction": _floats(light, 8), "reference_pixel": None, "on_material": False}
    mirror = _mirror_point(pose.centre, light)
    if mirror is not None:
        px, depth = project(intr, pose, mirror[None])
        if depth[0] > 0 and 0 <= px[0, 0] < intr.width and 0 <= px[0, 1] < intr.height:
            info["reference_pixel"] = _floats(px[0], 4)
        info["on_material"] = bool(abs(mirror[0]) <= size[0] / 2 and abs(mirror[1]) <= size[1] / 2)
    return info


def write_ground_truth(
    gt: Path,
    setup: Setup,
    sensor: Sensor,
    ref_diffuse: np.ndarray,
    ref_cover: np.ndarray,
    light: np.ndarray,
    imu: ImuModel,
    truth_frames: list,
    floor: np.ndarray,
) -> None:
    """ground_truth/: truth.yaml and its images (docs/DESIGN.md section 2). ``floor``: the
    specular floor in reference pixels, linear radiance (:class:`SpecularFloor`)."""
    intr, planned, tex, flat = setup.intr, setup.planned, setup.textures, setup.flat
    m, tex_wh, e_rgb = setup.scene.material, setup.texture_wh, setup.irradiance
    h_ref = plane_homography(intr, planned[0].pose)
    ref_truth = sensor.quantise(linear_to_srgb(np.clip(sensor.signal(ref_diffuse), 0, 1)))
    write_atomic(gt / "diffuse_reference.png", sensor.encode(ref_truth, lossy=False))
    floor_truth = sensor.quantise(linear_to_srgb(np.clip(sensor.signal(ref_diffuse + floor), 0, 1)))
    write_atomic(gt / "diffuse_floor_reference.png", sensor.encode(floor_truth, lossy=False))
    tex_sensor = Sensor(sensor.exposure, 0, 0, sensor.bit_depth)
    tex_radiance = texture_radiance(flat)
    tex_signal = np.clip(tex_radiance * sensor.exposure, 0, 1)
    tex_truth = tex_sensor.quantise(linear_to_srgb(tex_signal))
    write_atomic(gt / "diffuse_texture.png", sensor.encode(tex_truth, lossy=False))
    write_atomic(gt / "albedo.png", sensor.encode(tex.albedo_srgb, lossy=False))
    mask = np.where(ref_cover >= 0.5, 255, 0).astype(np.uint8)
    write_atomic(gt / "material_mask.png", cv2.imencode(".png", mask)[1].tobytes())
    if tex.roughness is not None:
        write_atomic(
            gt / "roughness.png",
            cv2.imencode(
                ".png", np.clip(np.rint(tex.roughness * 65535), 0, 65535).astype(np.uint16)
            )[1].tobytes(),
        )

    corners_world = np.concatenate([material_corners_world(m.size_m), np.zeros((4, 1))], axis=1)
    corners_ref, _ = project(intr, planned[0].pose, corners_world)
    tw, th = tex_wh
    tex_corner_px = np.array(
        [[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]]
    )
    tex_to_ref = h_ref @ texture_to_plane(m.size_m, tex_wh)
    tex_to_ref /= tex_to_ref[2, 2]
    assert np.allclose(apply_homography(tex_to_ref, tex_corner_px), corners_ref, atol=1e-6)
    # the floor in texture space: reference radiance sampled at each texel's centre
    floor_tex = cv2.warpPerspective(
        floor,
        tex_to_ref,
        (int(tw), int(th)),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    floor_signal = np.clip((tex_radiance + floor_tex) * sensor.exposure, 0, 1)
    write_atomic(
        gt / "diffuse_floor_texture.png",
        sensor.encode(tex_sensor.quantise(linear_to_srgb(floor_signal)), lossy=False),
    )
    truth = {
        "difftex_truth": 1,
        "diffuse_reference": "diffuse_reference.png",
        "diffuse_texture": "diffuse_texture.png",
        "diffuse_floor_reference": "diffuse_floor_reference.png",
        "diffuse_floor_texture": "diffuse_floor_texture.png",
        "albedo": "albedo.png",
        "albedo_encoding": "srgb",
        "material_size_m": _floats(m.size_m, 8),
        "material_corners": _matrix(corners_ref, 8),
        "material_mask": "material_mask.png",
        "roughness": "roughness.png" if tex.roughness is not None else None,
        "texture_size_px": [int(tw), int(th)],
        "texture_to_reference": _matrix(tex_to_ref, 12),
        "texture_convention": "texel (i, j) centre at OpenCV (i, j); texture corner (0, 0) is "
        "pixel coordinate (-0.5, -0.5)",
        "irradiance": _floats(e_rgb, 8),
        "exposure": sensor.exposure,
        "highlight": _highlight(setup, light),
        "imu": imu.record(),
        "camera_to_world_convention": "OpenCV camera axes (x right, y down, z forward) -> world "
        "(x east, y north, z up), metres",
        "frames": truth_frames,
    }
    write_atomic(gt / "truth.yaml", _yaml_bytes(truth))


def simulate(
    scene: Scene, out_dir: str | Path, progress: Callable[[int, int, str], None] | None = None
) -> SimulationResult:
    """Render ``scene`` into ``out_dir`` (created; should be empty). Returns timings.

    Thread-safe: simulations in one process take turns (Mitsuba's state is process-global).
    """
    with mitsuba_render.LOCK:
        return _simulate(scene, out_dir, progress)


def _simulate(scene: Scene, out_dir: str | Path, progress) -> SimulationResult:
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    setup = prepare(scene)
    intr, planned, env, flat = setup.intr, setup.planned, setup.env, setup.flat
    variant = mitsuba_render.choose_variant(scene.render.variant)
    renderer = specular_renderer(setup, variant)

    imu = ImuModel.from_spec(scene.imu, rng_for(scene, "drift"))
    reported = imu_orientations(imu, planned, rng_for(scene, "imu"))
    digest = scene.digest(code_version())
    n = len(planned)
    timings = {"diffuse_s": 0.0, "specular_s": 0.0, "encode_s": 0.0}

    def render_linear(i):
        t0 = time.perf_counter()
        diffuse, cover = diffuse_pass(flat, intr, planned[i].pose, scene.render.supersample)
        t1 = time.perf_counter()
        seed = int(rng_for(scene, "render", i).integers(0, 2**31 - 1))
        specular = renderer.render(intr, planned[i].pose, scene.render.spp, seed)
        timings["diffuse_s"] += t1 - t0
        timings["specular_s"] += time.perf_counter() - t1
        return diffuse, np.clip(specular, 0, None), cover

    ref_diffuse, ref_specular, ref_cover = render_linear(0)
    sensor = Sensor.locked(scene.camera, ref_diffuse + ref_specular, ref_diffuse, ref_cover >= 0.5)
    frames_yaml, truth_frames = [], []
    h_ref = plane_homography(intr, planned[0].pose)
    light = (
        sun_direction(scene.environment)
        if scene.environment.type == "sun"
        else brightest_direction(env, scene.environment.rotation_deg)
    )
    gains = exposure_gains(
        n,
        scene.camera.exposure_jitter,
        scene.camera.white_balance_jitter,
        rng_for(scene, "exposure"),
    )

    floor = SpecularFloor(intr.height, intr.width)
    for i in range(n):
        if i == 0:
            diffuse, specular = ref_diffuse, ref_specular
        else:
            diffuse, specular, _ = render_linear(i)
        t0 = time.perf_counter()
        jittered = None if np.all(gains[i] == 1.0) else gains[i]
        pixels = sensor.record(diffuse + specular, rng_for(scene, "noise", i), jittered)
        name = f"frames/{i:04d}{sensor.suffix}"
        write_atomic(out / name, sensor.encode(pixels))
        timings["encode_s"] += time.perf_counter() - t0
        pose = planned[i].pose
        h_frame = plane_homography(intr, pose)
        homography = h_ref @ np.linalg.inv(h_frame)
        homography /= homography[2, 2]
        floor.add(specular, homography)
        spec_signal = specular * sensor.exposure * (1.0 if jittered is None else jittered)
        frames_yaml.append(
            {
                "image": name,
                "time": round(planned[i].time, 6),
                "orientation": _floats(reported[i], 10),
            }
        )
        truth_frames.append(
            {
                "homography": _matrix(homography, 12),
                "orientation_true": _floats(matrix_to_quaternion(pose.device_rotation()), 12),
                "camera_to_world": _matrix(pose.camera_to_world(), 12),
                "azimuth_deg": round(planned[i].azimuth_deg, 6),
                "elevation_deg": round(planned[i].elevation_deg, 6),
                "distance_m": round(planned[i].distance_m, 6),
                "specular_max": round(float(spec_signal.max()), 6),
                "clipped_fraction": round(
                    float(
                        np.mean(np.any(sensor.signal(diffuse + specular, jittered) >= 1.0, axis=2))
                    ),
                    6,
                ),
                "exposure_gain_rgb": _floats(gains[i], 8),
            }
        )
        if progress is not None:
            progress(i + 1, n, name)

    write_ground_truth(
        out / "ground_truth",
        setup,
        sensor,
        ref_diffuse,
        ref_cover,
        light,
        imu,
        truth_frames,
        floor.result(),
    )

    capture = {
        "difftex_capture": 1,
        "camera": {
            "width": intr.width,
            "height": intr.height,
            "fx": float(intr.fx),
            "fy": float(intr.fy),
            "cx": float(intr.cx),
            "cy": float(intr.cy),
        },
        "reference": 0,
        "frames": frames_yaml,
        "metadata": {
            "renderer": f"mitsuba {mitsuba_render.version()}",
            "variant": variant,
            "scene": digest,
            "scene_name": scene.name,
            "simulator": code_version(),
            "spp": scene.render.spp,
            "sensor": sensor.metadata(),
        },
    }
    write_atomic(out / "capture.yaml", _yaml_bytes(capture))
    seconds = time.perf_counter() - t_start
    return SimulationResult(out, variant, seconds, seconds / n, n, timings)
