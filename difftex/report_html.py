"""OUT/report.html: a run's outcome for a person, without reading report.json.

One self-contained page (every picture a data URI, no link out of the file), written by the
:class:`HtmlReport` hook at the ``reporting`` point (:mod:`difftex.hooks`), so it is staged,
recorded in report.json's ``outputs`` and committed like every other run file. It shows, in
order: the warnings (with their pictures), the run products and every other picture the run
staged (whatever exists, debug pictures included: the list is not fixed), each frame of the
capture as a thumbnail marked used or dropped with the reason and its NCC, the stage times,
and the metrics when the capture has ground truth.

Sizes are capped so a 120-frame run stays a few MB: the texture at most
:data:`TEXTURE_SIDE` px on its longer side, every other picture :data:`PICTURE_SIDE`, frame
thumbnails :data:`FRAME_SIDE` (JPEG). The rendering helpers are the bench report's
(:mod:`difftex.bench.html`).
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from .bench.html import data_uri, figure, page, read_picture, to_display
from .hooks import NullHooks

REPORT_HTML = "report.html"
TEXTURE_SIDE = 1024
PICTURE_SIDE = 320
FRAME_SIDE = 200
PRODUCT_ORDER = ("texture.png", "diffuse.png", "confidence.png")
PICTURE_SUFFIXES = (".png", ".jpg", ".jpeg")

CSS = """
ul.warnings li { margin: 4px 0; } .warn { color: #a05a00; } .ok { color: #2a7a2a; }
img.texture { max-width: 100%; border: 1px solid #ddd; }
img.frame { border: 3px solid #2a7a2a; } figure.dropped img.frame { border-color: #b00; }
figure.dropped figcaption { color: #b00; } figcaption { max-width: 220px; }
"""


class HtmlReport(NullHooks):
    """The hook that stages report.html (``--no-report`` / ``report=False`` leaves it out)."""

    def reporting(self, report: dict, outdir, capture) -> None:
        text = render(report, outdir.staging, outdir.staged_files(), capture)
        outdir.write_bytes(REPORT_HTML, text.encode("utf-8"))


def render(report: dict, root: Path, files: list[str], capture=None) -> str:
    """The page for ``report``; ``files``: the run's pictures, relative to ``root``."""
    frames = report.get("frames", {})
    title = f"difftex run: {report.get('pipeline_name', '')}"
    used = frames.get("used", [])
    body = [
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="metrics">pipeline <code>{html.escape(str(report.get("pipeline")))}'
        f"</code> &middot; capture <code>{html.escape(str(report.get('capture')))}</code>"
        f" &middot; {len(used)} of {frames.get('total', '?')} frames used &middot; "
        f"{report.get('seconds_total', 0):.1f} s &middot; seed {report.get('seed')}</p>",
    ]
    body += warnings_section(report.get("warnings", []), root, files)
    body += pictures_section(root, files)
    if capture is not None:
        body += frames_section(frames, capture)
    body += stages_section(report.get("stages", []))
    body += metrics_section(report.get("metrics", {}))
    return page(title, body, CSS)


def _picture_uri(root: Path, rel: str, side: int) -> str | None:
    image = read_picture(Path(root) / rel, stored=True)
    if image is None:
        return None
    return data_uri(to_display(image, side, enlarge=False))


def warnings_section(warnings: list, root: Path, files: list[str]) -> list[str]:
    if not warnings:
        return ['<h2>Warnings</h2><p class="ok">none</p>']
    items, figs = [], []
    for w in warnings:
        where = f"{w.get('stage')}: " if w.get("stage") else ""
        items.append(
            f'<li class="warn"><code>{html.escape(str(w.get("code")))}</code> '
            f"{html.escape(where + str(w.get('message')))}</li>"
        )
        picture = w.get("picture")
        if picture and picture in files:
            uri = _picture_uri(root, picture, PICTURE_SIDE)
            if uri:
                figs.append(figure(uri, f"{w.get('code')}: {picture}"))
    out = ["<h2>Warnings</h2>", '<ul class="warnings">', *items, "</ul>"]
    if figs:
        out.append('<div class="figs">' + "".join(figs) + "</div>")
    return out


def pictures_section(root: Path, files: list[str]) -> list[str]:
    """The products first (texture large), then every other picture the run staged."""
    pictures = [f for f in files if f.lower().endswith(PICTURE_SUFFIXES)]
    ordered = [f for f in PRODUCT_ORDER if f in pictures]
    ordered += [f for f in pictures if f not in ordered and "/" not in f]
    ordered += [f for f in pictures if f not in ordered]
    out, figs = ["<h2>Pictures</h2>"], []
    for rel in ordered:
        image = read_picture(Path(root) / rel, stored=True)
        if image is None:
            continue
        side = TEXTURE_SIDE if rel == "texture.png" else PICTURE_SIDE
        caption = f"{rel} ({image.shape[1]}x{image.shape[0]})"
        uri = data_uri(to_display(image, side, enlarge=False))
        if rel == "texture.png":
            out.append(figure(uri, caption, "texture"))
        else:
            figs.append(figure(uri, caption))
    out.append('<div class="figs">' + "".join(figs) + "</div>")
    return out


def frame_caption(index: int, frames: dict, reference: int | None) -> tuple[bool, str]:
    """(used, caption) of one frame: used or the reason it was dropped, and its NCC."""
    used = index in set(frames.get("used", []))
    text = f"frame {index}" + (" (reference)" if index == reference else "")
    ncc = frames.get("ncc", {}).get(str(index))
    if ncc is not None:
        text += f", NCC {ncc:.3f}"
    reason = frames.get("dropped", {}).get(str(index))
    text += ": used" if used else f": dropped: {reason or 'not used'}"
    return used, text


def frames_section(frames: dict, capture) -> list[str]:
    out = ["<h2>Frames</h2>", '<div class="figs">']
    for frame in capture.frames:
        used, caption = frame_caption(frame.index, frames, capture.reference)
        image, why = capture.try_preview(frame.index)  # kept at decode: no second decode
        if image is None:  # an unreadable frame still gets its place (a grey square)
            image = np.full((FRAME_SIDE // 2, FRAME_SIDE // 2, 3), 128, np.uint8)
            caption += f" (cannot be shown: {why})"
        uri = data_uri(to_display(image, FRAME_SIDE, enlarge=False))
        fig = figure(uri, caption, "frame")
        out.append(fig if used else fig.replace("<figure>", '<figure class="dropped">', 1))
    out.append("</div>")
    return out


def stages_section(stages: list) -> list[str]:
    rows = "".join(
        f"<tr><td>{html.escape(str(s.get('id')))}</td>"
        f"<td><code>{html.escape(str(s.get('plugin')))}</code></td>"
        f'<td class="num">{float(s.get("seconds", 0)):.2f}</td>'
        f"<td>{'cached' if s.get('cached') else ''}</td></tr>"
        for s in stages
    )
    return [
        "<h2>Stages</h2>",
        f"<table><tr><th>stage</th><th>plugin</th><th>seconds</th><th></th></tr>{rows}</table>",
    ]


def metrics_section(metrics: dict) -> list[str]:
    """Against the ground truth, when the capture has one (else nothing)."""
    if not metrics:
        return []
    rows = "".join(
        f'<tr><td>{html.escape(k)}</td><td class="num">'
        f"{'-' if v is None else html.escape(f'{v:.4g}')}</td></tr>"
        for k, v in metrics.items()
    )
    return [
        "<h2>Metrics (ground truth)</h2>",
        f"<table><tr><th>metric</th><th>value</th></tr>{rows}</table>",
    ]
