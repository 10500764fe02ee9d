"""Scene files, version 1 (docs/simulator.md): parse, validate, override, digest.

A scene is YAML written by people, so every mistake is a :class:`difftex.errors.YamlError` at
``file:line:column`` (through :class:`difftex.yamlio.Node`). ``--set key=value`` overrides are
applied to the raw document before validation, so they are checked exactly like the file.
File references are relative to the scene file, or ``asset:NAME`` for the files shipped in
``difftex/simulator/assets``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from difftex.errors import YamlError
from difftex.yamlio import MarkedDict, Node, check_value, load_yaml, loads_yaml

from .environment import PROCEDURAL, EnvironmentSpec, Softbox
from .textures import GENERATORS, TextureSpec

SCENE_VERSION = 1
ASSETS = Path(__file__).parent / "assets"
HDR_SUFFIXES = (".hdr", ".exr")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
METALS = ("Al", "Ag", "Au", "Cu", "Cr", "none")


@dataclass
class SpecularSpec:
    """The specular layer: a dielectric coat (Fresnel of ``ior``) or a conductor."""

    type: str = "dielectric"
    roughness: float = 0.2  # GGX alpha
    strength: float = 1.0  # scales the reflection (1 = physical)
    ior: float = 1.5
    metal: str = "Al"
    roughness_map: TextureSpec | None = None
    roughness_range: tuple[float, float] = (0.05, 0.4)


@dataclass
class SecondMaterial:
    """A second material occupying the texture right of ``split`` (fraction of the width)."""

    split: float
    albedo: TextureSpec
    specular: SpecularSpec


@dataclass
class MaterialSpec:
    size_m: tuple[float, float] = (0.20, 0.15)
    texture_px: tuple[int, int] | None = None
    thickness_m: float = 0.0005
    albedo: TextureSpec = field(default_factory=lambda: TextureSpec("tiles"))
    specular: SpecularSpec = field(default_factory=SpecularSpec)
    second: SecondMaterial | None = None


@dataclass
class BaseSpec:
    """The table or base plate under the sample (at z = -thickness)."""

    albedo: tuple[float, float, float] = (0.35, 0.33, 0.3)  # sRGB
    specular: SpecularSpec = field(
        default_factory=lambda: SpecularSpec(roughness=0.35, strength=0.5)
    )
    pattern: TextureSpec | None = None
    plate_m: tuple[float, float] = (0.40, 0.30)
    size_m: float = 20.0


@dataclass
class CameraSpec:
    width: int = 640
    height: int = 480
    fov_deg: float = 66.0
    fx: float | None = None
    cx: float | None = None
    cy: float | None = None
    exposure: float | None = None  # fixed linear gain; None = auto at the reference
    exposure_target: float = 0.18  # auto: median linear luminance of the sample
    diffuse_headroom: float = 0.85  # auto: brightest diffuse value on the sample at most this
    read_noise: float = 0.002  # std of additive noise, linear units (1 = white)
    shot_noise: float = 0.0002  # variance per unit linear signal
    bit_depth: int = 8
    jpeg_quality: int | None = None
    vignetting: float = 0.0  # linear gain falls to 1 - v at the image corners
    exposure_jitter: float = 0.0  # sd of each frame's log gain (all channels); ref: 1
    white_balance_jitter: float = 0.0  # sd of each frame's extra log gain per channel


@dataclass
class TrajectorySpec:
    frames: int = 30  # frames besides the reference
    reference_fill: float = 0.6  # fraction of the image the sample spans at the reference
    reference_tilt_deg: float = 3.0
    reference_roll_deg: float = 4.0
    elevation_deg: tuple[float, float] = (35.0, 80.0)
    distance_scale: tuple[float, float] = (1.0, 1.6)  # times the reference distance
    aim_jitter_m: float = 0.015
    roll_deg: float = 12.0
    frame_interval_s: float = 0.6
    margin_px: float = 8.0


@dataclass
class ImuSpec:
    noise_deg: float = 0.5  # per-axis std of each frame's orientation error
    yaw_bias_deg: float = 2.0  # constant magnetometer heading error
    drift_deg_per_min: float = 1.0  # gyro drift rate (random constant axis)


@dataclass
class RenderSpec:
    spp: int = 16
    supersample: int = 3  # analytic diffuse: ss x ss samples per pixel (box)
    variant: str = "auto"
    max_depth: int = 2


@dataclass
class Scene:
    name: str
    seed: int
    material: MaterialSpec
    base: BaseSpec
    environment: EnvironmentSpec
    camera: CameraSpec
    trajectory: TrajectorySpec
    imu: ImuSpec
    render: RenderSpec
    path: Path | None = None

    def digest(self, code_version: str) -> str:
        """Content digest: the validated spec, referenced files' bytes and the code version."""
        h = hashlib.sha256()
        h.update(f"difftex-simulator {code_version}\n".encode())
        h.update(
            json.dumps(
                _canonical(dataclasses.asdict(self) | {"path": None}), sort_keys=True
            ).encode()
        )
        return h.hexdigest()


def _canonical(value):
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, Path):
        return "sha256:" + hashlib.sha256(value.read_bytes()).hexdigest()
    return value


# --------------------------------------------------------------------------- parsing helpers


def _vec(node: Node, key, n: int, default, kind=float, minimum=None, maximum=None):
    if not node.has(key):
        return default
    value = node.get(key, list)
    line_col = node.value_mark(key)
    if len(value) != n:
        node.fail(
            f"{node._name(key)} must be a list of {n} numbers",
            key,
            fix=f"write {key}: [{', '.join(['...'] * n)}]",
        )
    return tuple(
        check_value(
            v,
            kind,
            f"{node._name(key)}[{i}]",
            node.path,
            line_col,
            minimum=minimum,
            maximum=maximum,
        )
        for i, v in enumerate(value)
    )


def _range(node: Node, key, default, minimum=None, maximum=None):
    lo, hi = _vec(node, key, 2, default, minimum=minimum, maximum=maximum)
    if lo > hi:
        node.fail(f"{node._name(key)} must be [low, high] with low <= high", key)
    return (lo, hi)


def _file(node: Node, key, base_dir: Path, suffixes) -> Path:
    rel = node.get(key, str)
    path = ASSETS / rel[len("asset:") :] if rel.startswith("asset:") else base_dir / rel
    if path.suffix.lower() not in suffixes:
        node.fail(f"{node._name(key)} must be a {'/'.join(suffixes)} file, not {rel!r}", key)
    if not path.is_file():
        node.fail(
            f"file not found: {path}",
            key,
            fix="paths are relative to the scene file; 'asset:NAME' names a shipped asset",
        )
    return path


def _texture(node: Node, base_dir: Path, default_generator="noise") -> TextureSpec:
    node.check_keys(["generator", "image", "colors", "scale_m", "contrast", "seed", "blur_texels"])
    if node.has("generator") and node.has("image"):
        node.fail(
            f"{node.context} has both 'generator' and 'image'", "image", fix="keep one of them"
        )
    spec = TextureSpec()
    if node.has("image"):
        spec.image = _file(node, "image", base_dir, IMAGE_SUFFIXES)
    else:
        spec.generator = node.get("generator", str, default_generator, choices=GENERATORS)
    if node.has("colors"):
        colors = []
        for i, (item, mark) in enumerate(node.items_of("colors")):
            if (
                not isinstance(item, list)
                or len(item) != 3
                or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1
                    for v in item
                )
            ):
                raise YamlError(
                    f"{node._name('colors')}[{i}] must be an sRGB triple in [0, 1]",
                    node.path,
                    *mark,
                    fix="write colors: [[r, g, b], ...]",
                )
            colors.append([float(v) for v in item])
        spec.colors = colors
    spec.scale_m = node.get("scale_m", float, None, minimum=1e-4)
    spec.contrast = node.get("contrast", float, 1.0, minimum=0.0, maximum=4.0)
    spec.seed = node.get("seed", int, 0, minimum=0)
    spec.blur_texels = node.get("blur_texels", float, 1.0, minimum=0.0, maximum=20.0)
    return spec


def _specular(node: Node | None, base_dir: Path, default: SpecularSpec) -> SpecularSpec:
    if node is None:
        return dataclasses.replace(default)
    node.check_keys(
        ["type", "roughness", "strength", "ior", "metal", "roughness_map", "roughness_range"]
    )
    spec = SpecularSpec(
        type=node.get("type", str, default.type, choices=("dielectric", "conductor")),
        roughness=node.get("roughness", float, default.roughness, minimum=0.001, maximum=1.0),
        strength=node.get("strength", float, default.strength, minimum=0.0, maximum=10.0),
        ior=node.get("ior", float, default.ior, minimum=1.0, maximum=4.0),
        metal=node.get("metal", str, default.metal, choices=METALS),
    )
    rmap = node.child("roughness_map", None)
    if rmap is not None:
        spec.roughness_map = _texture(rmap, base_dir)
    spec.roughness_range = _range(
        node, "roughness_range", default.roughness_range, minimum=0.001, maximum=1.0
    )
    return spec


def _material(node: Node, base_dir: Path) -> MaterialSpec:
    node.check_keys(["size_m", "texture_px", "thickness_m", "albedo", "specular", "second"])
    m = MaterialSpec()
    m.size_m = _vec(node, "size_m", 2, m.size_m, minimum=0.01, maximum=5.0)
    if node.has("texture_px") and node.data["texture_px"] is not None:
        m.texture_px = _vec(node, "texture_px", 2, None, kind=int, minimum=8, maximum=8192)
    m.thickness_m = node.get("thickness_m", float, m.thickness_m, minimum=0.0, maximum=0.05)
    m.albedo = _texture(node.child("albedo"), base_dir, "tiles")
    m.specular = _specular(node.child("specular", None), base_dir, SpecularSpec())
    second = node.child("second", None)
    if second is not None:
        second.check_keys(["split", "albedo", "specular"], ["albedo"])
        spec2 = _specular(second.child("specular", None), base_dir, m.specular)
        if (
            spec2.type != m.specular.type
            or spec2.ior != m.specular.ior
            or spec2.metal != m.specular.metal
        ):
            second.fail(
                "the second material must share the specular type, ior and metal",
                "specular",
                fix="vary only roughness and strength between the two",
            )
        m.second = SecondMaterial(
            second.get("split", float, 0.5, minimum=0.05, maximum=0.95),
            _texture(second.child("albedo"), base_dir),
            spec2,
        )
    return m


def _base(node: Node | None, base_dir: Path) -> BaseSpec:
    b = BaseSpec()
    if node is None:
        return b
    node.check_keys(["albedo", "specular", "pattern", "plate_m", "size_m"])
    b.albedo = _vec(node, "albedo", 3, b.albedo, minimum=0.0, maximum=1.0)
    b.specular = _specular(node.child("specular", None), base_dir, b.specular)
    pattern = node.child("pattern", None)
    if pattern is not None:
        b.pattern = _texture(pattern, base_dir, "marks")
    b.plate_m = _vec(node, "plate_m", 2, b.plate_m, minimum=0.01, maximum=10.0)
    b.size_m = node.get("size_m", float, b.size_m, minimum=0.1)
    return b


def _environment(node: Node, base_dir: Path) -> EnvironmentSpec:
    node.check_keys(
        [
            "type",
            "file",
            "rotation_deg",
            "intensity",
            "resolution",
            "ambient",
            "ground",
            "softboxes",
            "zenith_radiance",
            "sky",
            "sun_azimuth_deg",
            "sun_elevation_deg",
            "sun_radius_deg",
            "sun_irradiance",
        ],
        ["type"],
    )
    e = EnvironmentSpec()
    e.type = node.get("type", str, choices=PROCEDURAL + ("hdr",))
    if e.type == "hdr":
        e.file = _file(node, "file", base_dir, HDR_SUFFIXES)
    elif node.has("file"):
        node.fail("'file' is only for type: hdr", "file", at_value=False)
    e.rotation_deg = node.get("rotation_deg", float, 0.0)
    e.intensity = node.get("intensity", float, 1.0, minimum=0.0)
    e.resolution = node.get(
        "resolution", int, 2048 if e.type == "sun" else 1024, minimum=64, maximum=8192
    )
    if e.resolution % 2:
        node.fail("resolution must be even", "resolution")
    e.ambient = list(_vec(node, "ambient", 3, tuple(e.ambient), minimum=0.0))
    e.ground = list(_vec(node, "ground", 3, tuple(e.ground), minimum=0.0))
    if node.has("softboxes"):
        boxes = []
        for i, (item, mark) in enumerate(node.items_of("softboxes")):
            b = Node(item, node.path, f"{node._name('softboxes')}[{i}]", mark)
            b.check_keys(
                ["azimuth_deg", "elevation_deg", "width_deg", "height_deg", "radiance"],
                ["azimuth_deg", "elevation_deg", "radiance"],
            )
            boxes.append(
                Softbox(
                    b.get("azimuth_deg", float),
                    b.get("elevation_deg", float, minimum=-90, maximum=90),
                    b.get("width_deg", float, 30.0, minimum=0.5, maximum=180),
                    b.get("height_deg", float, 20.0, minimum=0.5, maximum=90),
                    list(_vec(b, "radiance", 3, None, minimum=0.0)),
                )
            )
        e.softboxes = boxes
    e.zenith_radiance = node.get("zenith_radiance", float, e.zenith_radiance, minimum=0.0)
    e.sky = list(_vec(node, "sky", 3, tuple(e.sky), minimum=0.0))
    e.sun_azimuth_deg = node.get("sun_azimuth_deg", float, e.sun_azimuth_deg)
    e.sun_elevation_deg = node.get(
        "sun_elevation_deg", float, e.sun_elevation_deg, minimum=1.0, maximum=90.0
    )
    e.sun_radius_deg = node.get(
        "sun_radius_deg", float, e.sun_radius_deg, minimum=0.05, maximum=10.0
    )
    e.sun_irradiance = list(_vec(node, "sun_irradiance", 3, tuple(e.sun_irradiance), minimum=0.0))
    if e.type == "sun" and e.sun_radius_deg < 1.5 * 180.0 / (e.resolution / 2):
        node.fail(
            f"the sun disk ({e.sun_radius_deg} deg) is too small for a {e.resolution}-wide map",
            "sun_radius_deg",
            fix="raise resolution or sun_radius_deg",
        )
    return e


def _camera(node: Node | None) -> CameraSpec:
    c = CameraSpec()
    if node is None:
        return c
    node.check_keys(
        [
            "width",
            "height",
            "fov_deg",
            "fx",
            "cx",
            "cy",
            "exposure",
            "exposure_target",
            "diffuse_headroom",
            "read_noise",
            "shot_noise",
            "bit_depth",
            "jpeg_quality",
            "vignetting",
            "exposure_jitter",
            "white_balance_jitter",
        ]
    )
    c.width = node.get("width", int, c.width, minimum=16, maximum=8192)
    c.height = node.get("height", int, c.height, minimum=16, maximum=8192)
    if node.has("fov_deg") and node.has("fx"):
        node.fail("give either fov_deg or fx, not both", "fx", at_value=False)
    c.fov_deg = node.get("fov_deg", float, c.fov_deg, minimum=10.0, maximum=120.0)
    c.fx = node.get("fx", (float, type(None)), None, minimum=1.0)
    c.cx = node.get("cx", (float, type(None)), None)
    c.cy = node.get("cy", (float, type(None)), None)
    c.exposure = node.get("exposure", (float, type(None)), None, minimum=1e-9)
    c.exposure_target = node.get(
        "exposure_target", float, c.exposure_target, minimum=1e-4, maximum=1.0
    )
    c.diffuse_headroom = node.get(
        "diffuse_headroom", float, c.diffuse_headroom, minimum=0.01, maximum=1.0
    )
    c.read_noise = node.get("read_noise", float, c.read_noise, minimum=0.0, maximum=0.5)
    c.shot_noise = node.get("shot_noise", float, c.shot_noise, minimum=0.0, maximum=0.5)
    c.bit_depth = node.get("bit_depth", int, c.bit_depth, choices=(8, 16))
    c.jpeg_quality = node.get("jpeg_quality", (int, type(None)), None, minimum=1, maximum=100)
    if c.jpeg_quality is not None and c.bit_depth != 8:
        node.fail("JPEG frames are 8-bit", "jpeg_quality", fix="set bit_depth: 8")
    c.vignetting = node.get("vignetting", float, c.vignetting, minimum=0.0, maximum=0.9)
    c.exposure_jitter = node.get(
        "exposure_jitter", float, c.exposure_jitter, minimum=0.0, maximum=0.5
    )
    c.white_balance_jitter = node.get(
        "white_balance_jitter", float, c.white_balance_jitter, minimum=0.0, maximum=0.5
    )
    return c


def _trajectory(node: Node | None) -> TrajectorySpec:
    t = TrajectorySpec()
    if node is None:
        return t
    node.check_keys(
        [
            "frames",
            "reference_fill",
            "reference_tilt_deg",
            "reference_roll_deg",
            "elevation_deg",
            "distance_scale",
            "aim_jitter_m",
            "roll_deg",
            "frame_interval_s",
            "margin_px",
        ]
    )
    t.frames = node.get("frames", int, t.frames, minimum=0, maximum=2000)
    t.reference_fill = node.get(
        "reference_fill", float, t.reference_fill, minimum=0.05, maximum=0.95
    )
    t.reference_tilt_deg = node.get(
        "reference_tilt_deg", float, t.reference_tilt_deg, minimum=0.0, maximum=20.0
    )
    t.reference_roll_deg = node.get(
        "reference_roll_deg", float, t.reference_roll_deg, minimum=0.0, maximum=180.0
    )
    t.elevation_deg = _range(node, "elevation_deg", t.elevation_deg, minimum=5.0, maximum=90.0)
    t.distance_scale = _range(node, "distance_scale", t.distance_scale, minimum=0.3, maximum=20.0)
    t.aim_jitter_m = node.get("aim_jitter_m", float, t.aim_jitter_m, minimum=0.0)
    t.roll_deg = node.get("roll_deg", float, t.roll_deg, minimum=0.0, maximum=180.0)
    t.frame_interval_s = node.get("frame_interval_s", float, t.frame_interval_s, minimum=0.0)
    t.margin_px = node.get("margin_px", float, t.margin_px, minimum=0.0)
    return t


def _imu(node: Node | None) -> ImuSpec:
    i = ImuSpec()
    if node is None:
        return i
    node.check_keys(["noise_deg", "yaw_bias_deg", "drift_deg_per_min"])
    i.noise_deg = node.get("noise_deg", float, i.noise_deg, minimum=0.0, maximum=45.0)
    i.yaw_bias_deg = node.get("yaw_bias_deg", float, i.yaw_bias_deg, minimum=-180, maximum=180)
    i.drift_deg_per_min = node.get("drift_deg_per_min", float, i.drift_deg_per_min, minimum=0.0)
    return i


def _render(node: Node | None) -> RenderSpec:
    r = RenderSpec()
    if node is None:
        return r
    node.check_keys(["spp", "supersample", "variant", "max_depth"])
    r.spp = node.get("spp", int, r.spp, minimum=1, maximum=65536)
    r.supersample = node.get("supersample", int, r.supersample, minimum=1, maximum=8)
    r.variant = node.get("variant", str, r.variant, choices=("auto", "scalar_rgb", "llvm_ad_rgb"))
    r.max_depth = node.get("max_depth", int, r.max_depth, minimum=1, maximum=16)
    return r


TOP_KEYS = [
    "difftex_scene",
    "name",
    "seed",
    "material",
    "base",
    "environment",
    "camera",
    "trajectory",
    "imu",
    "render",
]


def parse_scene(data, path: str | Path, base_dir: Path | None = None) -> Scene:
    """Validate a loaded scene document (a MarkedDict from :func:`load_yaml`)."""
    path = Path(path)
    base_dir = base_dir if base_dir is not None else path.parent
    node = Node(data, path)
    node.check_keys(TOP_KEYS, ["difftex_scene", "material", "environment"])
    version = node.get("difftex_scene", int)
    if version != SCENE_VERSION:
        node.fail(
            f"unsupported scene version {version}",
            "difftex_scene",
            fix="this difftex reads difftex_scene: 1",
        )
    return Scene(
        name=node.get("name", str, path.stem),
        seed=node.get("seed", int, 0, minimum=0),
        material=_material(node.child("material"), base_dir),
        base=_base(node.child("base", None), base_dir),
        environment=_environment(node.child("environment"), base_dir),
        camera=_camera(node.child("camera", None)),
        trajectory=_trajectory(node.child("trajectory", None)),
        imu=_imu(node.child("imu", None)),
        render=_render(node.child("render", None)),
        path=path,
    )


def set_value(data, dotted: str, value, where: str) -> None:
    """Set ``a.b.c`` in a raw scene document, creating sections as needed."""
    keys = dotted.strip().split(".")
    if not all(keys):
        raise YamlError(
            f"override key {dotted!r} is not a dotted name",
            where,
            fix="write --set camera.width=320",
        )
    node = data
    for i, k in enumerate(keys[:-1]):
        child = node.get(k)
        if child is None:
            child = MarkedDict()
            child.mark = getattr(node, "mark", (None, None))
            node[k] = child
        elif not isinstance(child, dict):
            raise YamlError(
                f"override {dotted!r}: {'.'.join(keys[: i + 1])} is not a mapping",
                where,
                fix="override a key inside a section",
            )
        node = child
    node[keys[-1]] = value


def apply_overrides(data, overrides, path: str | Path | None = None) -> None:
    """Apply ``key.sub=value`` strings (values parsed as YAML) to a raw scene document."""
    for text in overrides:
        where = f"--set {text}"
        key, sep, raw = text.partition("=")
        if not sep:
            raise YamlError(
                f"override {text!r} is not key=value", where, fix="write --set camera.width=320"
            )
        set_value(data, key, loads_yaml(raw, where) if raw.strip() else None, where)


def load_scene(path: str | Path, overrides=(), values: dict | None = None) -> Scene:
    """Read, override and validate a scene file.

    ``overrides`` are ``--set`` strings (``"camera.width=320"``); ``values`` maps dotted keys to
    Python values (``{"camera.width": 320}``); both are validated like the file.
    """
    path = Path(path)
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise YamlError("a scene must be a mapping", path, fix="start with difftex_scene: 1")
    if not overrides and not values:
        return parse_scene(data, path)
    parse_scene(load_yaml(path), path)  # the file's own errors keep their positions
    apply_overrides(data, overrides, path)
    for key, value in (values or {}).items():
        set_value(data, key, value, f"override {key}")
    try:
        return parse_scene(data, path)
    except YamlError as exc:
        given = [*overrides, *(f"{k}={v!r}" for k, v in (values or {}).items())]
        raise YamlError(
            f"{exc.message} (after overrides {', '.join(given)})",
            path,
            fix=exc.fix or "fix the --set value",
        ) from None


def builtin_scene_path(name: str) -> Path:
    """A scene by name: the repository's ``scenes/NAME.yaml`` or a shipped asset scene."""
    for folder in (Path(__file__).resolve().parent.parent / "scenes", ASSETS):
        candidate = folder / f"{name}.yaml"
        if candidate.is_file():
            return candidate
    raise YamlError(
        f"no built-in scene named {name!r}",
        name,
        fix="pass a scene file path or one of the names in scenes/",
    )


def validate_scene_file(path: str | Path) -> None:
    """``difftex validate`` hook (entry point ``difftex.validators: difftex_scene``): raises
    :class:`YamlError` with file:line:column if the scene is invalid."""
    load_scene(path)
