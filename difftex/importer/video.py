"""Import a video (whatever this OpenCV's FFmpeg reads: mp4, mov, avi, mkv, ...).

Sampling: the video is cut into consecutive windows, ``count`` of equal length (default) or one
per ``1/fps`` seconds, and the sharpest frame of each window is kept (sharpness = variance of
the Laplacian of a downscaled grey copy). A kept frame is then dropped as blurred when its
sharpness is below ``blur_ratio`` times the median of its neighbours' (``NEIGHBOURS`` windows
each side), and as a duplicate when it differs from the previous kept frame by less than
``duplicate_level`` (mean absolute difference of 64-pixel-wide grey thumbnails, 0-255 scale),
as when the phone rests or the encoder repeats frames. Comparing with neighbours instead of a
fixed threshold keeps the test meaningful for any texture and resolution.

Frames are written as lossless PNG; times come from the container (``CAP_PROP_POS_MSEC``), or
from the frame rate when the container gives none. OpenCV turns frames upright by the video's
rotation metadata. A video gives no intrinsics (pass ``--hfov``) and no absolute time (a log is
synchronised by time since the first frame plus ``--time-offset``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import CaptureError
from ..imageio import write_image_atomic
from .assemble import (
    ImportResult,
    camera_block,
    check_options,
    choose_reference,
    focal_from_35mm,
    focal_from_hfov,
    intrinsics_hint,
    orientations_from_log,
)
from .formats import VIDEO_SUFFIXES  # noqa: F401 (re-exported, as it was defined here)
from .orientation_logs import OrientationLog
from .writer import CaptureWriter, capture_document

log = logging.getLogger("difftex.importer")

DEFAULT_COUNT = 60
DEFAULT_BLUR_RATIO = 0.3
DEFAULT_DUPLICATE_LEVEL = 1.0
NEIGHBOURS = 2
SHARPNESS_WIDTH = 640
THUMB_WIDTH = 64


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian of a grey copy at most SHARPNESS_WIDTH pixels wide."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    if grey.shape[1] > SHARPNESS_WIDTH:
        scale = SHARPNESS_WIDTH / grey.shape[1]
        grey = cv2.resize(
            grey,
            (SHARPNESS_WIDTH, max(1, round(grey.shape[0] * scale))),
            interpolation=cv2.INTER_AREA,
        )
    return float(cv2.Laplacian(grey.astype(np.float32), cv2.CV_32F).var())


def thumbnail(image: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h = max(1, round(grey.shape[0] * THUMB_WIDTH / grey.shape[1]))
    return cv2.resize(grey, (THUMB_WIDTH, h), interpolation=cv2.INTER_AREA).astype(np.float32)


@dataclass
class Candidate:
    """The sharpest frame of one window, already written to a scratch PNG."""

    window: int
    index: int  # frame number in the video
    time: float  # seconds since the first frame
    sharpness: float
    thumb: np.ndarray
    path: Path
    drop: str | None = None


def _open(path: Path) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise CaptureError(
            "OpenCV cannot open the video",
            path,
            fix="convert it to H.264 MP4, or pass a folder of photos",
        )
    return cap


def _count_frames(path: Path) -> int:
    cap = _open(path)
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n


def sample_video(
    path: Path,
    scratch: Path,
    *,
    fps: float | None = None,
    count: int | None = None,
    blur_ratio: float = DEFAULT_BLUR_RATIO,
    duplicate_level: float = DEFAULT_DUPLICATE_LEVEL,
) -> tuple[list[Candidate], dict]:
    """Candidates (with ``drop`` set for blurred and duplicate ones) and a summary dict."""
    cap = _open(path)
    native_fps = cap.get(cv2.CAP_PROP_FPS)
    if not (native_fps and math.isfinite(native_fps) and native_fps > 0):
        native_fps = 30.0
        log.warning("%s: the video states no frame rate; assuming 30 fps", path)
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    if fps is None:
        count = count or DEFAULT_COUNT
        if total <= 0:
            total = _count_frames(path)
    candidates: list[Candidate] = []
    window_best: tuple | None = None  # (candidate fields, frame) of the open window

    def flush():
        if window_best is not None:
            fields, image = window_best
            out = scratch / f"w{fields[0]:06d}.png"
            write_image_atomic(out, image)
            candidates.append(Candidate(*fields, thumbnail(image), out))

    index, last_time, use_container_time = 0, -1.0, True
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        if index > 0 and (not math.isfinite(t) or t <= last_time):
            use_container_time = False
        if not use_container_time:
            t = index / native_fps
        if index == 0:
            first_time = t
        last_time = t
        window = (
            int(math.floor(t * fps + 1e-9))
            if fps is not None
            else min(count - 1, index * count // max(total, 1))
        )
        s = sharpness(frame)
        if window_best is None or window != window_best[0][0]:
            flush()
            window_best = ((window, index, t, s), frame)
        elif s > window_best[0][3]:
            window_best = ((window, index, t, s), frame)
        index += 1
    flush()
    cap.release()
    if index == 0:
        raise CaptureError(
            "the video has no frames OpenCV can decode", path, fix="convert it to H.264 MP4"
        )
    for c in candidates:  # seconds since the first frame of the video
        c.time -= first_time
    values = np.array([c.sharpness for c in candidates])
    for k, c in enumerate(candidates):
        around = np.concatenate(
            [values[max(0, k - NEIGHBOURS) : k], values[k + 1 : k + 1 + NEIGHBOURS]]
        )
        if len(around) >= 2 and c.sharpness < blur_ratio * float(np.median(around)):
            c.drop = (
                f"blurred: sharpness {c.sharpness:.1f} < {blur_ratio:g} x neighbours' "
                f"median {float(np.median(around)):.1f}"
            )
    previous = None
    for c in candidates:
        if c.drop:
            continue
        if previous is not None:
            diff = float(np.mean(np.abs(c.thumb - previous.thumb)))
            if diff < duplicate_level:
                c.drop = f"duplicate of frame {previous.index} (mean difference {diff:.2f})"
                continue
        previous = c
    summary = {
        "fps": round(float(native_fps), 3),
        "frames_decoded": index,
        "sampling": f"{fps:g} per second" if fps is not None else f"{count} windows",
        "windows": len(candidates),
        "blurred": [c.index for c in candidates if c.drop and c.drop.startswith("blur")],
        "duplicates": [c.index for c in candidates if c.drop and c.drop.startswith("dup")],
        "times": "container" if use_container_time else "frame rate",
    }
    return candidates, summary


def import_video(
    video: str | Path,
    out: str | Path,
    *,
    orientation_log: OrientationLog | None = None,
    time_offset: float = 0.0,
    sync: str = "auto",
    reference=None,
    fps: float | None = None,
    count: int | None = None,
    hfov: float | None = None,
    focal_35mm: float | None = None,
    blur_ratio: float = DEFAULT_BLUR_RATIO,
    duplicate_level: float = DEFAULT_DUPLICATE_LEVEL,
    overwrite: bool = False,
) -> ImportResult:
    """Sample ``video`` into capture directory ``out`` (refused unless absent or empty)."""
    video = Path(video)
    if not video.is_file():
        raise CaptureError("video file not found", video, fix="check the path")
    check_options(time_offset, hfov, video, blur_ratio=blur_ratio, focal_35mm=focal_35mm)
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise CaptureError(f"--fps {fps:g} must be positive", video, fix="pass e.g. --fps 3")
    if count is not None and count < 1:
        raise CaptureError(f"--count {count} must be at least 1", video, fix="pass e.g. --count 60")
    if fps is not None and count is not None:
        raise CaptureError("--fps and --count both given", video, fix="pass only one of them")
    if sync == "epoch":
        raise CaptureError(
            "a video has no absolute frame times for --sync epoch",
            video,
            fix="use --sync relative (the default for videos) with --time-offset",
        )
    with CaptureWriter(out, overwrite=overwrite, source=video) as writer:
        candidates, summary = sample_video(
            video,
            writer.scratch_dir(),
            fps=fps,
            count=count,
            blur_ratio=blur_ratio,
            duplicate_level=duplicate_level,
        )
        kept = [c for c in candidates if c.drop is None]
        if not kept:
            raise CaptureError(
                "every sampled frame was dropped as blurred or a duplicate",
                video,
                fix="lower --blur-ratio or sample more frames (--count)",
            )
        dropped = {f"frame {c.index}": c.drop for c in candidates if c.drop}
        if dropped:
            log.info(
                "%s: %d sampled frames dropped (%d blurred, %d duplicates)",
                video,
                len(dropped),
                len(summary["blurred"]),
                len(summary["duplicates"]),
            )
        times = [c.time for c in kept]
        orientations, sync_info = orientations_from_log(
            orientation_log, times, None, time_offset, "relative"
        )
        names = [f"frame {c.index}" for c in kept]
        ref, ref_rule = choose_reference(reference, names, orientations, video)
        frames = []
        for i, (c, q) in enumerate(zip(kept, orientations)):
            rel = writer.move(c.path, f"{i:04d}_f{c.index:06d}.png")
            frames.append({"image": rel, "time": c.time, "orientation": q})
        height, width = cv2.imread(
            str(writer.stage / frames[0]["image"]), cv2.IMREAD_UNCHANGED
        ).shape[:2]
        if hfov is not None:
            focal, camera_from = focal_from_hfov(width, hfov), f"--hfov {hfov:g} deg"
        elif focal_35mm is not None:
            focal = focal_from_35mm(width, height, focal_35mm)
            camera_from = f"--focal-35mm {focal_35mm:g} mm"
        else:
            focal = camera_from = None
        camera = camera_block(width, height, focal)
        metadata = {
            "source": str(video.resolve()),
            "source_kind": "video",
            "sources": [c.index for c in kept],
            "video": summary,
            "skipped": dropped,
            "camera_from": camera_from if camera else None,
            "camera_hint": None if camera else intrinsics_hint(),
            "reference_rule": ref_rule,
            "orientation": sync_info,
        }
        doc = capture_document(
            frames, ref, camera, {k: v for k, v in metadata.items() if v not in (None, {}, [])}
        )
        writer.commit(doc)
    return ImportResult(
        out=Path(out),
        kind="video",
        frames=len(frames),
        reference=ref,
        reference_name=names[ref],
        oriented=sum(q is not None for q in orientations),
        camera=camera,
        skipped=dropped,
        metadata=doc["metadata"],
    )
