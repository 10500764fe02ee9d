"""OUT/report.html (difftex/report_html.py): written for every CLI/API run unless --no-report,
recorded in report.json's outputs, self-contained (no URL, no file path), one thumbnail per
frame, the texture, every staged picture, the warnings."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser

import cv2
import numpy as np
import pytest
from helpers import write_capture
from warning_stages import PIPE, Mean, Pick

from difftex import cli
from difftex.registry import Registry
from difftex.report_html import FRAME_SIDE, TEXTURE_SIDE, frame_caption


class Page(HTMLParser):
    """Every <img> (its attributes) and the visible text of a page."""

    def __init__(self):
        super().__init__()
        self.images, self.text, self.tags = [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.images.append(dict(attrs))

    def handle_data(self, data):
        self.text.append(data)


@pytest.fixture
def cli_run(tmp_path, monkeypatch):
    registry = Registry()
    for cls in (Pick, Mean):
        registry.add(cls, "tests")
    monkeypatch.setattr("difftex.pipeline.default_registry", lambda: registry)
    (tmp_path / "p.yaml").write_text(PIPE)
    cap = write_capture(tmp_path / "cap", n_frames=5, size=(1600, 1200))

    def run(out, *flags):
        return cli.main(
            [
                "run",
                str(tmp_path / "p.yaml"),
                "--capture",
                str(cap),
                "--out",
                str(tmp_path / out),
                "--no-cache",
                "--set",
                "pick.count=3",
                *flags,
            ]
        )

    return run, tmp_path


def _uri_size(uri: str) -> tuple[int, int]:
    import base64

    data = base64.b64decode(uri.split(",", 1)[1])
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return img.shape[1], img.shape[0]


def test_report_html_loads_and_shows_the_run(cli_run):
    run, tmp = cli_run
    assert run("out") == 0
    out = tmp / "out"
    text = (out / "report.html").read_text(encoding="utf-8")
    report = json.loads((out / "report.json").read_text())
    assert "report.html" in report["outputs"]  # recorded like every run file
    page = Page()
    page.feed(text)
    page.close()
    assert page.tags[0] == "html" and "body" in page.tags
    srcs = [img["src"] for img in page.images]
    # self-contained: every picture inline, no link to a URL or a file
    assert srcs and all(s.startswith("data:image/") for s in srcs)
    assert not re.search(r"https?:", text)
    assert not re.search(r"""(src|href)=["'](?!data:)""", text)
    alts = [img["alt"] for img in page.images]
    frames = [a for a in alts if a.startswith("frame ")]
    assert len(frames) == 5  # one thumbnail per frame of the capture, used or not
    assert sum("dropped: not selected" in a for a in frames) == 2
    assert sum(a.endswith(": used") for a in frames) == 3
    assert any(a.startswith("frame 0 (reference)") for a in frames)
    # the texture and every other staged picture (the debug ones included)
    for rel in report["outputs"]:
        if rel.endswith(".png"):
            assert any(rel in a for a in alts), rel
    words = " ".join(page.text)
    assert "the mean is not a minimum" in words and "not_minimum" in words
    assert "warn.mean" in words  # the stage times table
    # size caps: frames (1600 px) as small thumbnails, nothing wider than the texture cap
    frame_uris = [img["src"] for img in page.images if img["alt"].startswith("frame ")]
    assert all(max(_uri_size(u)) <= FRAME_SIDE for u in frame_uris)
    assert all(max(_uri_size(s)) <= TEXTURE_SIDE for s in srcs)


def test_no_report(cli_run):
    run, tmp = cli_run
    assert run("out", "--no-report") == 0
    assert not (tmp / "out" / "report.html").exists()
    assert "report.html" not in json.loads((tmp / "out" / "report.json").read_text())["outputs"]


def test_overwrite_replaces_report_html(cli_run):
    run, tmp = cli_run
    assert run("out") == 0
    assert run("out", "--overwrite", "--no-report") == 0  # the old page is difftex's: removed
    assert not (tmp / "out" / "report.html").exists()


def test_frame_caption():
    frames = {
        "used": [0, 2],
        "ncc": {"2": 0.931, "1": 0.5},
        "dropped": {"1": "ncc 0.50 below threshold 0.75"},
    }
    assert frame_caption(0, frames, 0) == (True, "frame 0 (reference): used")
    assert frame_caption(2, frames, 0) == (True, "frame 2, NCC 0.931: used")
    assert frame_caption(1, frames, 0) == (
        False,
        "frame 1, NCC 0.500: dropped: ncc 0.50 below threshold 0.75",
    )
