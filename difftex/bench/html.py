"""report.html: one self-contained page (every picture embedded as a data URI).

Top: the summary tables (the same text as summary.md) and the plots. Then, for each scene, the
reference frame and the truth (diffuse_reference with the true quad, diffuse_texture), and per
pipeline the estimated diffuse image, an error heat map against the truth, the segmentation mask
with the fitted rectangle (yellow) and the true one (red), and the texture.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import cv2
import numpy as np

from .summary import SUMMARY_METRICS, fmt, run_label, summary_lines

THUMB_WIDTH = 320
#: |diffuse - truth| at or above this many levels (0..255) is drawn at the top of the colour map
HEAT_SCALE_LEVELS = 32.0
JPEG_QUALITY = 88

CSS = """
body { font-family: system-ui, sans-serif; margin: 24px; color: #222; max-width: 1500px; }
h1 { margin-bottom: 4px; } h2 { margin-top: 28px; border-bottom: 1px solid #ccc; }
.cards { display: flex; flex-wrap: wrap; gap: 14px; align-items: flex-start; }
section.card { border: 1px solid #ddd; border-radius: 4px; padding: 4px 12px; max-width: 100%;
               overflow-x: auto; }
section.card h2 { margin-top: 6px; font-size: 17px; }
section.card p { font-size: 12px; color: #555; max-width: 460px; }
table { border-collapse: collapse; margin: 8px 0 16px; font-size: 13px; }
td, th { border: 1px solid #ccc; padding: 3px 7px; }
th { background: #f2f2f2; } td.num { text-align: right; }
.figs { display: flex; flex-wrap: wrap; gap: 10px; }
figure { margin: 0; } figcaption { font-size: 12px; color: #555; max-width: 320px; }
img.thumb { width: 320px; image-rendering: auto; border: 1px solid #ddd; }
img.plot { max-width: 100%; border: 1px solid #ddd; }
.run { border: 1px solid #ddd; padding: 8px; margin: 10px 0; border-radius: 4px; }
.run h4 { margin: 0 0 6px; } .error { color: #b00; }
.metrics { font-size: 12px; }
"""


# --------------------------------------------------------------------------- pictures


def data_uri(image: np.ndarray, kind: str = "jpeg") -> str:
    """``image`` (uint8 BGR or grey) as a data URI."""
    if kind == "png":
        ok, buf = cv2.imencode(".png", image)
    else:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("cannot encode image")
    return f"data:image/{kind};base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def to_display(image: np.ndarray, width: int = THUMB_WIDTH, *, enlarge: bool = True) -> np.ndarray:
    """Float [0,1] or integer image -> uint8 BGR, resized to ``width`` (``enlarge`` False:
    only made smaller, to at most ``width`` on its longer side)."""
    from difftex.metrics import to_levels

    h, w = image.shape[:2]
    if image.dtype != np.uint8 and not enlarge and max(h, w) > width:
        # shrunk before it is quantised: no float64 copy of a full-size picture (at 5 MP,
        # 120 MB a copy); area averaging commutes with the scaling up to rounding
        small = max(1, round(w * width / max(h, w))), max(1, round(h * width / max(h, w)))
        image = cv2.resize(np.asarray(image), small, interpolation=cv2.INTER_AREA)
    if image.dtype == np.uint8:  # as it is: no float copy of a full-size picture
        img = image
    else:
        img = np.clip(to_levels(image) + 0.5, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = img[..., :3]
    h, w = img.shape[:2]
    if not enlarge:
        if max(h, w) <= width:
            return np.ascontiguousarray(img)
        width = max(1, round(w * width / max(h, w)))
    if w != width:
        interp = cv2.INTER_AREA if w > width else cv2.INTER_NEAREST
        img = cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=interp)
    return img


def draw_quad(img: np.ndarray, corners, scale: float, colour, thickness: int = 2) -> None:
    if corners is None:
        return
    shift = 4
    pts = np.round((np.asarray(corners, float) + 0.5) * scale * (1 << shift) - 0.5 * (1 << shift))
    cv2.polylines(
        img, [pts.astype(np.int32).reshape(-1, 1, 2)], True, colour, thickness, cv2.LINE_AA, shift
    )


def heat_map(
    diffuse: np.ndarray, truth: np.ndarray, corners, scale_levels: float = HEAT_SCALE_LEVELS
) -> np.ndarray:
    """|diffuse - truth| (levels, mean over channels) in the inferno colour map; outside the
    scored region (the true quad eroded as diffuse_mse does) dimmed."""
    from difftex.metrics import DEFAULT_ERODE_PX, quad_mask, to_levels

    err = np.abs(to_levels(diffuse) - to_levels(truth))
    if err.ndim == 3:
        err = err.mean(axis=2)
    grey = np.clip(err / scale_levels * 255.0, 0, 255).astype(np.uint8)
    heat = cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO)
    if corners is not None:
        inside = quad_mask(err.shape, corners, DEFAULT_ERODE_PX)
        heat[~inside] = (heat[~inside] * 0.3).astype(np.uint8)
    return heat


def read_picture(path: Path, stored: bool = False) -> np.ndarray | None:
    """A picture as float [0, 1] (``stored``: its pixels as stored, e.g. uint8, which
    :func:`to_display` shows without a float copy), or None when it is missing or cannot be
    read."""
    from difftex.imageio import read_image, to_float

    if not path.is_file():
        return None
    try:
        image = read_image(path)
    except Exception:
        return None
    return image if stored else to_float(image)


_read = read_picture


def figure(uri: str, caption: str, css_class: str = "thumb") -> str:
    """An embedded picture with its caption (the text escaped)."""
    return (
        f'<figure><img class="{css_class}" src="{uri}" alt="{html.escape(caption)}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


_figure = figure


def page(title: str, body: list[str], css: str = "") -> str:
    """A whole self-contained page: the bench's style (plus ``css``) and ``body``."""
    return "\n".join(
        [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>{html.escape(title)}</title>",
            f"<style>{CSS}{css}</style></head><body>",
            *body,
            "</body></html>",
        ]
    )


class SceneImages:
    """Truth and reference of one input, loaded once for all its runs."""

    def __init__(self, capture_dir: str):
        from difftex.capture import open_capture

        self.capture = open_capture(capture_dir)
        self.reference = self.capture.load(self.capture.reference)
        truth = self.capture.truth
        self.corners = None if truth is None else truth.material_corners
        self.diffuse_truth = None if truth is None else truth.load("diffuse_reference")
        self.texture_truth = None if truth is None else truth.load("diffuse_texture")

    def scale(self) -> float:
        return THUMB_WIDTH / self.reference.shape[1]

    def figures(self) -> list[str]:
        out = [
            _figure(
                data_uri(to_display(self.reference)), f"reference frame {self.capture.reference}"
            )
        ]
        if self.diffuse_truth is not None:
            img = to_display(self.diffuse_truth)
            draw_quad(img, self.corners, self.scale(), (0, 0, 255), 1)
            out.append(_figure(data_uri(img), "truth: diffuse_reference (true quad in red)"))
        if self.texture_truth is not None:
            out.append(_figure(data_uri(to_display(self.texture_truth)), "truth: diffuse_texture"))
        return out


def run_figures(row: dict, out: Path, scene: SceneImages) -> list[str]:
    run_dir = out / row["out"]
    figs = []
    diffuse = _read(run_dir / "diffuse.png")
    if diffuse is not None:
        figs.append(_figure(data_uri(to_display(diffuse)), "estimated diffuse"))
        if scene.diffuse_truth is not None and diffuse.shape == scene.diffuse_truth.shape:
            heat = to_display(heat_map(diffuse, scene.diffuse_truth, scene.corners))
            figs.append(
                _figure(
                    data_uri(heat),
                    f"|diffuse - truth|, 0 to {HEAT_SCALE_LEVELS:.0f} levels (inferno)",
                )
            )
    mask = _read(run_dir / "debug" / "segment-mask.png")
    base = mask if mask is not None else diffuse
    if base is not None:
        img = to_display(base)
        draw_quad(img, row.get("corners"), scene.scale(), (0, 230, 255), 2)
        draw_quad(img, scene.corners, scene.scale(), (0, 0, 255), 1)
        what = "segmentation mask" if mask is not None else "diffuse"
        figs.append(_figure(data_uri(img), f"{what}, fitted rectangle (yellow), truth (red)"))
    texture = _read(run_dir / "texture.png")
    if texture is not None:
        figs.append(
            _figure(data_uri(to_display(texture)), f"texture {texture.shape[1]}x{texture.shape[0]}")
        )
    return figs


# --------------------------------------------------------------------------- text

_BOLD = re.compile(r"\*\*(.+?)\*\*")
_CODE = re.compile(r"`([^`]+)`")


def _inline(text: str) -> str:
    text = html.escape(text).replace("&amp;nbsp;", "&nbsp;")
    text = _BOLD.sub(r"<b>\1</b>", text)
    return _CODE.sub(r"<code>\1</code>", text)


def markdown_to_html(lines: list[str]) -> str:
    """The subset of Markdown that summary.md uses: headings, pipe tables, paragraphs.
    Image lines are left out (the page embeds the plots itself)."""
    out: list[str] = []
    table: list[list[str]] = []

    def flush():
        if not table:
            return
        head, body = table[0], [r for r in table[2:]]
        out.append("<table><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr>")
        for r in body:
            out.append(
                "<tr>"
                + "".join(
                    f'<td class="{"num" if i else ""}">{_inline(c)}</td>' for i, c in enumerate(r)
                )
                + "</tr>"
            )
        out.append("</table>")
        table.clear()

    in_card = False
    for line in lines:
        if line.startswith("|"):
            table.append([c.strip() for c in line.strip().strip("|").split("|")])
            continue
        flush()
        if not line.strip() or line.startswith("!["):
            continue
        m = re.match(r"^(#{1,4}) (.*)$", line)
        if m:
            level = len(m.group(1))
            if level == 2:
                out.append("</section>" if in_card else '<div class="cards">')
                out.append('<section class="card">')
                in_card = True
            out.append(f"<h{level}>{_inline(m.group(2))}</h{level}>")
        else:
            out.append(f"<p>{_inline(line)}</p>")
    flush()
    if in_card:
        out.append("</section></div>")
    return "\n".join(out)


def _metrics_text(row: dict) -> str:
    parts = [f"{k} {fmt(row['metrics'][k], k)}" for k in SUMMARY_METRICS if k in row["metrics"]]
    parts.append(
        f"{fmt(row['seconds_total'])} s, peak RSS {fmt(row['peak_rss_mb'])} MB, "
        f"{row['frames_kept']} of {row['frames_selected']} selected frames kept"
    )
    return " &middot; ".join(html.escape(p) for p in parts)


def scene_sections(results: dict, out: Path) -> list[str]:
    parts = ["<h2>Pictures</h2>"]
    for inp in results["inputs"]:
        rows = [r for r in results["runs"] if r["scene"] == inp["name"]]
        parts.append(f"<h3>{html.escape(inp['name'])}</h3>")
        if inp["capture"] is None:
            parts.append(
                f'<p class="error">{html.escape(inp["kind"])} '
                f"<code>{html.escape(inp['path'])}</code> was not rendered</p>"
            )
            continue
        parts.append(
            f'<p class="metrics">{html.escape(inp["kind"])} '
            f"<code>{html.escape(inp['path'])}</code> &rarr; capture "
            f"<code>{html.escape(inp['capture'])}</code></p>"
        )
        try:
            scene = SceneImages(inp["capture"])
        except Exception as exc:
            parts.append(f'<p class="error">capture cannot be shown: {html.escape(str(exc))}</p>')
            continue
        parts.append('<div class="figs">' + "".join(scene.figures()) + "</div>")
        for row in rows:
            parts.append('<div class="run">')
            parts.append(f"<h4>{html.escape(run_label(row))}</h4>")
            if row["status"] != "ok":
                parts.append(
                    f'<p class="error">{html.escape(row["status"])}: '
                    f"{html.escape(row['error'] or '')}</p>"
                )
            else:
                parts.append(f'<p class="metrics">{_metrics_text(row)}</p>')
            parts.append('<div class="figs">' + "".join(run_figures(row, out, scene)) + "</div>")
            parts.append("</div>")
    return parts


def render_report(results: dict, out: Path, plots: dict[str, Path] | None = None) -> str:
    parts = [markdown_to_html(summary_lines(results))]
    if plots:
        parts.append('<h2>Plots</h2><div class="figs">')
        for name, path in plots.items():
            uri = "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode()
            parts.append(
                f'<figure><img class="plot" src="{uri}" alt="{html.escape(name)}">'
                f"<figcaption>{html.escape(name)}</figcaption></figure>"
            )
        parts.append("</div>")
    parts += scene_sections(results, Path(out))
    return page(f"difftex bench: {results['name']}", parts)


def write_report(results: dict, path: Path, plots: dict[str, Path] | None = None) -> None:
    path = Path(path)
    path.write_text(render_report(results, path.parent, plots))
