"""Reading and writing frame images safely.

OpenCV's ``imread`` returns a partial image with only a printed warning for a truncated JPEG or
PNG, so :func:`read_image` checks the container's end marker itself before decoding, refuses a
file whose contents are another format than its name says, and refuses images whose header
promises more pixels than a budget (decompression bombs: PNG, JPEG, TIFF and EXR headers are
read) before decoding. libjpeg reports damaged entropy-coded data only as a warning printed on
stderr and returns the damaged picture anyway, so JPEG decodes watch stderr and such a warning
makes the frame unusable (damage that desynchronises nothing decodes silently and is left to
the scorer; docs/reliability.md). A file larger than its header's picture can need is refused
by its size before it is read (:func:`read_frame_bytes`); float frames holding non-finite or
absurd values are refused after decoding; EXR decodes through Mitsuba where OpenCV has no
OpenEXR codec. Writes go to a temporary name in the same folder and are renamed into place.
"""

from __future__ import annotations

import io
import os
import re
import struct
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from .errors import FrameError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr")
#: refuse frames with more pixels than this (about 16k x 12k) unless told otherwise
DEFAULT_PIXEL_BUDGET = 200_000_000
#: environment variable that overrides DEFAULT_PIXEL_BUDGET (:func:`configured_pixel_budget`)
PIXEL_BUDGET_ENV = "DIFFTEX_PIXEL_BUDGET"
_SUFFIX_FORMATS = {
    ".png": "PNG",
    ".jpg": "JPEG",
    ".jpeg": "JPEG",
    ".tif": "TIFF",
    ".tiff": "TIFF",
    ".exr": "EXR",
}
#: libjpeg warnings that mean the picture it returned is damaged (jerror.h JWRN_*)
_JPEG_DAMAGE = re.compile(
    r"Corrupt JPEG data[^\n]*|Premature end of JPEG file|Invalid SOS "
    r"parameters[^\n]*|Inconsistent progression sequence[^\n]*|"
    r"Application transferred too few scanlines"
)
_STDERR_LOCK = threading.Lock()
#: a frame file may hold at most this many bytes per pixel (4 float32 channels, uncompressed) ...
BYTES_PER_PIXEL_CAP = 16
#: ... plus this much metadata
METADATA_BYTES_CAP = 16 * 2**20
#: cap for a file whose header gives no picture size (it cannot decode as a frame anyway)
UNPARSED_BYTES_CAP = 256 * 2**20
#: bytes read first to find the picture size in the header (JPEG's can follow 64 KiB of EXIF)
HEADER_BYTES = 2**20
#: the values a float (linear radiance) frame may hold; 65504 is the largest half float
FLOAT_RANGE = (-1.0, 65504.0)


def __getattr__(name: str):
    """``imageio.cv2`` on first use: OpenCV is imported lazily (a fifth of a second that the
    CLI's start and ``difftex --version`` do not need)."""
    if name == "cv2":
        import cv2

        return cv2
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def configured_pixel_budget(default: int = DEFAULT_PIXEL_BUDGET) -> int:
    """The pixel budget: ``$DIFFTEX_PIXEL_BUDGET`` (a positive integer) if set, else ``default``."""
    text = os.environ.get(PIXEL_BUDGET_ENV, "").strip()
    if not text:
        return default
    try:
        value = int(text.replace("_", ""))
    except ValueError:
        value = 0
    if value <= 0:
        raise FrameError(
            f"{PIXEL_BUDGET_ENV}={text!r} is not a positive integer",
            PIXEL_BUDGET_ENV,
            fix=f"set {PIXEL_BUDGET_ENV} to a pixel count, e.g. {DEFAULT_PIXEL_BUDGET}",
        )
    return value


def sniff_format(data: bytes) -> str | None:
    """PNG, JPEG, TIFF or EXR by the file's magic bytes; None if none of them."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "PNG"
    if data[:2] == b"\xff\xd8":
        return "JPEG"
    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "TIFF"
    if data[:4] == b"\x76\x2f\x31\x01":
        return "EXR"
    return None


def _png_size(data: bytes):
    if len(data) >= 24 and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    return None


_JPEG_SOF = (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF)


def jpeg_frame_header(data: bytes) -> int | None:
    """Offset of a JPEG's start-of-frame marker (baseline, progressive, lossless...), found by
    walking the marker segments; None if there is none before the end of the data."""
    i = 2
    n = len(data)
    while i + 9 < n:
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        if marker in _JPEG_SOF:
            return i
        i += 2 + struct.unpack(">H", data[i + 2 : i + 4])[0]
    return None


def _jpeg_size(data: bytes):
    i = jpeg_frame_header(data)
    if i is None:
        return None
    h, w = struct.unpack(">HH", data[i + 5 : i + 9])
    return w, h


def _tiff_size(data: bytes, read=None):
    """(width, height) of the first image of a classic or BigTIFF file, or None; ``read(offset,
    count)`` fetches bytes beyond ``data`` (the IFD may sit at the end of a large file)."""
    read = read or (lambda start, count: data[start : start + count])
    try:
        order = "<" if data[:2] == b"II" else ">"
        big = struct.unpack(order + "H", data[2:4])[0] == 43
        if big:
            offset = struct.unpack(order + "Q", data[8:16])[0]
            count = struct.unpack(order + "Q", read(offset, 8))[0]
            first, step, head, vfmt = offset + 8, 20, 12, "Q"
        else:
            offset = struct.unpack(order + "I", data[4:8])[0]
            count = struct.unpack(order + "H", read(offset, 2))[0]
            first, step, head, vfmt = offset + 2, 12, 8, "I"
        count = min(count, 4096)
        table = read(first, count * step)
        found = {}
        for k in range(count):
            entry = table[k * step : (k + 1) * step]
            tag, kind = struct.unpack(order + "HH", entry[:4])
            if tag in (256, 257):
                value = entry[head:]
                found[tag] = (
                    struct.unpack(order + "H", value[:2])[0]
                    if kind == 3
                    else struct.unpack(order + vfmt, value)[0]
                )
        return (found[256], found[257]) if len(found) == 2 else None
    except (struct.error, KeyError):
        return None


def _exr_size(data: bytes):
    """(width, height) of an OpenEXR file's data window (first part), or None."""
    i = 8
    try:
        while i < len(data) and data[i] != 0:
            name_end = data.index(b"\0", i)
            type_end = data.index(b"\0", name_end + 1)
            size = struct.unpack("<i", data[type_end + 1 : type_end + 5])[0]
            value = data[type_end + 5 : type_end + 5 + size]
            if data[i:name_end] == b"dataWindow" and data[name_end + 1 : type_end] == b"box2i":
                x0, y0, x1, y1 = struct.unpack("<iiii", value[:16])
                return x1 - x0 + 1, y1 - y0 + 1
            if size < 0:
                return None
            i = type_end + 5 + size
    except (ValueError, struct.error):
        return None
    return None


def check_container(data: bytes, path: Path, pixel_budget: int | None = None) -> None:
    """Raise :class:`FrameError` if ``data`` is empty, truncated, not the format its name says,
    or too large to decode (``pixel_budget`` None: :func:`configured_pixel_budget`)."""
    budget = configured_pixel_budget() if pixel_budget is None else pixel_budget
    if not data:
        raise FrameError("empty image file", path, fix="re-export or remove the frame")
    fmt = sniff_format(data)
    named = _SUFFIX_FORMATS.get(Path(path).suffix.lower())
    if fmt is not None and named is not None and fmt != named:
        raise FrameError(
            f"the file holds {fmt} data but is named {Path(path).suffix}",
            path,
            fix=f"rename it with the {fmt} extension (and in capture.yaml)",
        )
    size = None
    if fmt == "TIFF":
        size = _tiff_size(data)
    elif fmt == "EXR":
        size = _exr_size(data)
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if b"IEND" not in data[-16:]:
            raise FrameError("truncated PNG (no IEND chunk)", path, fix="re-export the frame")
        size = _png_size(data)
    elif data[:2] == b"\xff\xd8":
        if b"\xff\xd9" not in data.rstrip(b"\x00")[-4:]:
            raise FrameError(
                "truncated JPEG (no end-of-image marker)", path, fix="re-export the frame"
            )
        size = _jpeg_size(data)
    if size is not None and (size[0] <= 0 or size[1] <= 0):
        raise FrameError(
            f"image header gives an invalid size {size[0]}x{size[1]}",
            path,
            fix="re-export the frame",
        )
    if size is not None and size[0] * size[1] > budget:
        raise FrameError(
            f"image of {size[0]}x{size[1]} pixels exceeds the pixel budget of {budget}",
            path,
            fix=f"downscale it or raise the budget ({PIXEL_BUDGET_ENV})",
        )


def header_size(head: bytes, read=None) -> tuple[int, int] | None:
    """(width, height) that a PNG, JPEG, TIFF or EXR header promises, from the file's first
    bytes (``read(offset, count)``: more of the file, for a TIFF's IFD); None if unreadable."""
    fmt = sniff_format(head)
    if fmt == "PNG":
        return _png_size(head)
    if fmt == "JPEG":
        return _jpeg_size(head)
    if fmt == "TIFF":
        return _tiff_size(head, read)
    if fmt == "EXR":
        return _exr_size(head)
    return None


def frame_byte_cap(pixels: int) -> int:
    """The largest file a frame of ``pixels`` pixels can need: 4 float32 channels, stored
    uncompressed, plus metadata (EXIF, ICC, XMP, thumbnails)."""
    return pixels * BYTES_PER_PIXEL_CAP + METADATA_BYTES_CAP


def read_frame_bytes(path: str | Path, pixel_budget: int | None = None) -> bytes:
    """The bytes of the image file ``path``, after checking by its size alone, before reading
    it, that it can be a frame: a regular file no larger than :func:`frame_byte_cap` of the
    pixels its header promises (of the pixel budget when the header is unreadable, at most
    UNPARSED_BYTES_CAP). Raises :class:`FrameError`."""
    from .safeio import UnsafeFileError, open_regular

    path = Path(path)
    budget = configured_pixel_budget() if pixel_budget is None else pixel_budget
    limit = frame_byte_cap(budget)
    try:
        with open_regular(path, limit, "frame") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(HEADER_BYTES)

            def read(start: int, count: int) -> bytes:
                if start + count <= len(head):
                    return head[start : start + count]
                f.seek(start)
                return f.read(min(count, HEADER_BYTES))

            promised = header_size(head, read)
            if promised is not None and promised[0] > 0 and promised[1] > 0:
                limit = min(limit, frame_byte_cap(promised[0] * promised[1]))
                what = f"a {promised[0]}x{promised[1]} picture"
            else:
                limit = min(limit, UNPARSED_BYTES_CAP)
                what = "a frame whose header gives no size"
            if size > limit:
                raise FrameError(
                    f"file of {size} bytes is larger than {what} can need ({limit} bytes)",
                    path,
                    fix="re-export the frame (the file is damaged or padded)",
                )
            f.seek(0)
            data = f.read(limit + 1)
    except UnsafeFileError as exc:
        if "does not exist" in exc.reason:
            raise FrameError("image file not found", path, fix="check the frame path") from None
        raise FrameError(f"cannot read image: it {exc.reason}", path, fix=exc.fix) from None
    except OSError as exc:
        raise FrameError(
            f"cannot read image: {exc.strerror or exc}", path, fix="check the file"
        ) from None
    if len(data) > limit:
        raise FrameError(
            f"file grew past {limit} bytes while being read",
            path,
            fix="let the frame finish writing",
        )
    return data


def check_frame_file(path: str | Path, pixel_budget: int | None = None) -> None:
    """:func:`read_frame_bytes` and :func:`check_container`: the cheap checks of a frame file
    made without decoding it. Raises :class:`FrameError`."""
    check_container(read_frame_bytes(path, pixel_budget), Path(path), pixel_budget)


def read_image(path: str | Path, pixel_budget: int | None = None) -> np.ndarray:
    """Decode an image as stored (uint8/uint16/float32, 1, 3 or 4 channels, BGR order);
    ``pixel_budget`` None: :func:`configured_pixel_budget`."""
    path = Path(path)
    data = read_frame_bytes(path, pixel_budget)
    check_container(data, path, pixel_budget)
    is_jpeg = sniff_format(data) == "JPEG"
    if sniff_format(data) == "EXR":
        image = _decode_exr(data, path)
        _check_radiometric(image, path)
        return image
    import cv2  # here, not at import: `difftex --version` and the CLI's start skip it

    if is_jpeg:  # libjpeg's damage warnings are needed on every decode
        image, messages = _decode_watching_stderr(data)
    else:  # other codecs fail outright; their message is fetched only then
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        messages = "" if image is not None and image.size else _decode_watching_stderr(data)[1]
    if image is None or image.size == 0:
        detail = f" ({' '.join(messages.split())[:200]})" if messages.strip() else ""
        raise FrameError(
            f"cannot decode image (corrupt or unsupported format){detail}",
            path,
            fix="re-export the frame as PNG or JPEG",
        )
    damage = _JPEG_DAMAGE.search(messages)
    if damage:
        raise FrameError(
            f"damaged JPEG data (libjpeg: {damage.group(0).strip()})",
            path,
            fix="re-export or remove the frame",
        )
    if is_jpeg:
        _check_dc_desync(data, image, path)
    if messages.strip():  # harmless codec warnings (and other threads' text) pass through
        try:
            sys.stderr.write(messages if messages.endswith("\n") else messages + "\n")
        except (OSError, ValueError):
            pass
    _check_radiometric(image, path)
    return image


#: JPEG decoding at 1/2, 1/4 or 1/8 scale (libjpeg's scaled inverse DCT) for a preview
_REDUCED_COLOUR = {
    2: "IMREAD_REDUCED_COLOR_2",
    4: "IMREAD_REDUCED_COLOR_4",
    8: "IMREAD_REDUCED_COLOR_8",
}


def read_preview(
    path: str | Path, long_side: int, size: tuple[int, int], pixel_budget: int | None = None
) -> np.ndarray | None:
    """A JPEG of ``size`` (width, height) as stored, decoded at a reduced scale whose long side
    is still at least ``long_side`` (libjpeg scales while it decodes: a 5 MP frame at 1/4 in
    ~4 ms against ~35 ms); None for any other file, or where libjpeg complains (the caller
    decodes it whole, with every check and its message). For pictures of a frame
    (report.html), not its pixels: the container checks hold as in :func:`read_image`, but
    the DC desynchronisation check needs the full-size picture and is left out. Raises
    :class:`FrameError` for a file that cannot be read or fails the container checks."""
    path = Path(path)
    data = read_frame_bytes(path, pixel_budget)
    check_container(data, path, pixel_budget)
    if sniff_format(data) != "JPEG" or _jpeg_size(data) != tuple(size):
        return None
    width, height = size
    factor = max((f for f in _REDUCED_COLOUR if max(width, height) // f >= long_side), default=None)
    if factor is None:
        return None
    import cv2

    # as stored: no EXIF rotation (read_image's IMREAD_UNCHANGED applies none either)
    flags = getattr(cv2, _REDUCED_COLOUR[factor]) | cv2.IMREAD_IGNORE_ORIENTATION
    image, messages = _decode_watching_stderr(data, flags)
    if image is None or image.size == 0 or image.ndim != 3 or _JPEG_DAMAGE.search(messages):
        return None
    return image


def _check_radiometric(image: np.ndarray, path: Path) -> None:
    """Refuse a float frame holding NaN, infinity or values no radiance can take (beyond
    FLOAT_RANGE): the stages' arithmetic would overflow or assert on them."""
    if image.dtype.kind != "f":
        return
    low, high = FLOAT_RANGE
    finite = np.isfinite(image)
    if not finite.all():
        bad = int(image.size - np.count_nonzero(finite))
        raise FrameError(
            f"float image holds {bad} non-finite values (NaN or infinity)",
            path,
            fix="re-export the frame with finite values",
        )
    lo, hi = float(image.min()), float(image.max())
    if lo < low or hi > high:
        raise FrameError(
            f"float image holds values from {lo:.3g} to {hi:.3g}, outside the "
            f"radiometric range {low:g}..{high:g} (1 is white)",
            path,
            fix="re-export the frame scaled so that white is 1",
        )


def _decode_exr(data: bytes, path: Path) -> np.ndarray:
    """An OpenEXR frame as float32 (BGR, BGRA or grey, like OpenCV's reader): through OpenCV
    where it was built with OpenEXR, else through the ``OpenEXR`` package (a dependency: the
    OpenCV wheels on PyPI ship without the codec)."""
    import cv2

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is not None and image.size:
        return image.astype(np.float32, copy=False)
    import OpenEXR

    try:
        with OpenEXR.File(io.BytesIO(data)) as exr:
            channels = {name: channel.pixels for name, channel in exr.channels().items()}
    except Exception as exc:  # the bindings raise RuntimeError for any damaged file
        detail = " ".join(str(exc).split())[:200]
        raise FrameError(
            f"cannot decode image (corrupt or unsupported EXR: {detail})",
            path,
            fix="re-export the frame",
        ) from None
    return _exr_planes_as_bgr(channels, path)


def encode_exr(image: np.ndarray) -> bytes:
    """A BGR (or grey) float image as OpenEXR bytes: 32-bit float ``RGB`` (or ``Y``), ZIP.

    Through the ``OpenEXR`` package, as :func:`_decode_exr` reads it (the OpenCV wheels have no
    EXR codec). Nothing is clipped or rescaled: the values are stored as given, so the file
    holds exactly what the caller computed (e.g. linear light for texture.exr). The bytes are
    a function of the pixels alone (no timestamp in the header), so runs stay reproducible."""
    import OpenEXR

    pixels = np.asarray(image, dtype=np.float32)
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[..., 0]
    if pixels.ndim == 2:
        channels = {"Y": np.ascontiguousarray(pixels)}
    elif pixels.ndim == 3 and pixels.shape[2] in (3, 4):
        order = [2, 1, 0, 3][: pixels.shape[2]]  # OpenCV's BGR(A) -> EXR's RGB(A)
        channels = {"RGBA"[: pixels.shape[2]]: np.ascontiguousarray(pixels[..., order])}
    else:
        raise ValueError(f"cannot write an EXR of shape {pixels.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    buf = io.BytesIO()
    OpenEXR.File(header, channels).write(buf)
    return buf.getvalue()


def _exr_planes_as_bgr(channels: dict, path: Path) -> np.ndarray:
    """OpenEXR's channels (interleaved ``RGB``/``RGBA``, separate ``R``, ``G``, ``B``(, ``A``) or
    ``Y``) in OpenCV's channel order."""
    for name in ("RGBA", "RGB"):
        if name in channels and np.ndim(channels[name]) == 3:
            rgb = np.asarray(channels[name], np.float32)
            order = [2, 1, 0, 3][: rgb.shape[2]]
            return np.ascontiguousarray(rgb[..., order])
    if all(c in channels for c in "RGB"):
        names = "BGRA" if "A" in channels else "BGR"
        return np.ascontiguousarray(
            np.stack([np.asarray(channels[c], np.float32) for c in names], axis=-1)
        )
    if "Y" in channels and np.ndim(channels["Y"]) == 2:
        return np.asarray(channels["Y"], np.float32)
    raise FrameError(
        f"EXR holds no RGB or Y channels (it has {', '.join(sorted(channels))})",
        path,
        fix="re-export the frame with R, G, B (or Y) channels",
    )


def _check_dc_desync(data: bytes, image: np.ndarray, path: Path) -> None:
    """Refuse a JPEG that libjpeg decoded out of step without a warning
    (:mod:`difftex.jpegdesync`); ``DIFFTEX_JPEG_DESYNC_CHECK=0`` turns the check off."""
    if os.environ.get("DIFFTEX_JPEG_DESYNC_CHECK", "1").strip() == "0":
        return
    from .jpegdesync import find_dc_desync, mcu_size

    mcu = mcu_size(data)
    found = find_dc_desync(image, mcu) if mcu is not None else None
    if found is not None:
        raise FrameError(
            f"damaged JPEG data: {found.describe()}",
            path,
            fix="re-export or remove the frame (DIFFTEX_JPEG_DESYNC_CHECK=0 skips this check)",
        )


def _decode_watching_stderr(data: bytes, flags: int | None = None) -> tuple[np.ndarray | None, str]:
    """``cv2.imdecode`` with file descriptor 2 redirected to a temporary file: the codecs'
    warnings (which OpenCV neither raises nor returns) come back as text. Other text written
    meanwhile comes back too (:func:`read_image` passes it on). Watched decodes take turns, as
    fd 2 is process-wide (so JPEG frames decode one at a time)."""
    import cv2

    flags = cv2.IMREAD_UNCHANGED if flags is None else flags
    buf = np.frombuffer(data, np.uint8)
    with _STDERR_LOCK:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError, AttributeError):
            return cv2.imdecode(buf, flags), ""
        try:
            with tempfile.TemporaryFile() as sink:
                os.dup2(sink.fileno(), 2)
                try:
                    image = cv2.imdecode(buf, flags)
                finally:
                    os.dup2(saved, 2)
                sink.seek(0)
                text = sink.read().decode("utf-8", "replace")
        finally:
            os.close(saved)
    return image, text


def to_float(image: np.ndarray) -> np.ndarray:
    """Stored pixels -> float32 in [0, 1] (float images are passed through)."""
    if image.dtype in (np.uint8, np.uint16):  # scaled in place: one float copy, not two
        out = image.astype(np.float32)
        out *= np.float32(1 / 255) if image.dtype == np.uint8 else np.float32(1 / 65535)
        return out
    return image.astype(np.float32, copy=False)


#: rows of an image quantised at a time by :func:`from_float` (its temporaries stay in cache)
QUANTISE_BAND_ROWS = 64


def from_float(image: np.ndarray, dtype, clip_unit: bool = False) -> np.ndarray:
    """float32 in [0, 1] -> ``dtype`` (uint8, uint16 or float32), rounded and clipped;
    ``clip_unit``: clipped to [0, 1] first (as ``from_float(np.clip(image, 0, 1), dtype)``).

    Integer outputs are computed in bands of rows, each band as the whole image would be (the
    same values bit for bit): at 5 MP a whole-image float temporary is 60 MB of fresh pages,
    several times the arithmetic's cost."""
    dtype = np.dtype(dtype)
    image = np.asarray(image)
    if dtype not in (np.uint8, np.uint16):
        out = image.astype(np.float32)
        return np.clip(out, 0.0, 1.0, out=out) if clip_unit else out
    peak = 255.0 if dtype == np.uint8 else 65535.0
    out = np.empty(image.shape, dtype)
    for r0 in range(0, image.shape[0], QUANTISE_BAND_ROWS):
        band = image[r0 : r0 + QUANTISE_BAND_ROWS]
        if clip_unit:
            band = np.clip(band, 0.0, 1.0)
        scaled = band * peak
        np.rint(scaled, out=scaled)
        out[r0 : r0 + QUANTISE_BAND_ROWS] = np.clip(scaled, 0, peak, out=scaled)
    return out


def _umask_at_import() -> int:
    # os.umask can only be read by setting it: done once, before any thread of ours writes
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_IMPORT_UMASK = _umask_at_import()


def current_umask() -> int:
    """The process's umask: Linux's ``/proc/self/status`` (reading it changes nothing, so a
    later ``os.umask`` is seen), else the umask when this module was imported."""
    try:
        with open("/proc/self/status", "rb") as fh:
            for line in fh:
                if line.startswith(b"Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return _IMPORT_UMASK


def file_mode() -> int:
    """The mode ``open()`` would give a new file: 0o666 less the umask (0644 by default)."""
    return 0o666 & ~current_umask()


def dir_mode() -> int:
    """The mode ``mkdir`` would give a new folder: 0o777 less the umask (0755 by default)."""
    return 0o777 & ~current_umask()


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    The file gets the umask's mode, as any tool's output would: ``mkstemp`` makes 0600, which
    would hide run outputs and captures from other users and tools."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), file_mode())
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def encode_image(image: np.ndarray, suffix: str = ".png") -> bytes:
    if suffix.lower() == ".exr":
        return encode_exr(image)
    import cv2

    ok, buf = cv2.imencode(suffix, image)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {image.dtype} image as {suffix}")
    return buf.tobytes()


def write_image_atomic(path: str | Path, image: np.ndarray) -> None:
    """Encode by the path's suffix and write atomically."""
    write_atomic(path, encode_image(image, Path(path).suffix or ".png"))
