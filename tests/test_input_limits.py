"""Bad values in user-written inputs (issue 16, round two): capture.yaml's sensor block and
intrinsics, huge and non-finite numbers, truth.yaml, --set, the frame-cache variable, orientation
logs. Each is refused with exit code 2 (or the project's error class) naming the file and line,
and a document with too many values is refused from its parser events, in bounded memory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from helpers import line_of, write_capture

from difftex.capture import open_capture
from difftex.cli import main
from difftex.errors import CaptureError, PipelineError, YamlError
from difftex.importer.orientation_logs import read_log
from difftex.pipeline import load_pipeline
from difftex.yamlio import (
    MAX_YAML_VALUES,
    _count_values,
    _expanded_size,
    _MarkingLoader,
    loads_yaml,
)

REPO = Path(__file__).resolve().parents[1]
HUGE = "9" * 400


def validate(path, capsys) -> tuple[int, str]:
    rc = main(["validate", str(path)])
    return rc, capsys.readouterr().err


@pytest.fixture()
def cap(tmp_path):
    return write_capture(tmp_path / "cap")


# --------------------------------------------------------------------------- metadata.sensor


@pytest.mark.parametrize(
    "sensor, key",
    [
        ("{read_noise: -1.0, shot_noise: 0.001}", "read_noise"),
        ("{read_noise: true, shot_noise: 0.001}", "read_noise"),
        ("{bit_depth: -8}", "bit_depth"),
        ("{bit_depth: '8'}", "bit_depth"),
        ("{vignetting: -10}", "vignetting"),
        ("{vignetting: 1.5}", "vignetting"),
        ("{vignetting: '0.2'}", "vignetting"),
        ("{white_level: 1.0e-300}", "white_level"),
        ("{read_noise: 2.0}", "read_noise"),  # sd above the whole signal range
        ("{shot_noise: .nan}", "shot_noise"),
        ("{exposure: " + HUGE + "}", "exposure"),
        ("{jpeg_quality: 0}", "jpeg_quality"),
        ("{tone_curve: gamma22}", "tone_curve"),
        ("{black_level: 2.0, white_level: 1.0}", "black_level"),
        ("[1, 2]", "sensor"),
        ("abc", "sensor"),
        ("3", "sensor"),
    ],
)
def test_bad_sensor_values_are_refused_at_their_line(cap, capsys, sensor, key):
    text = (cap / "capture.yaml").read_text() + f"metadata:\n  source: test\n  sensor: {sensor}\n"
    (cap / "capture.yaml").write_text(text)
    rc, err = validate(cap / "capture.yaml", capsys)
    assert rc == 2, err
    assert f"capture.yaml:{line_of(text, '  sensor:')}:" in err and key in err, err
    assert len(err.strip().splitlines()) == 1


def test_the_simulators_sensor_block_and_unknown_sensor_keys_are_accepted(cap, capsys):
    block = {
        "read_noise": 0.002,
        "shot_noise": 0.0004,
        "gain": 0.0004,
        "white_level": 1.0,
        "black_level": 0.0,
        "bit_depth": 8,
        "tone_curve": "srgb",
        "jpeg_quality": None,
        "vignetting": 0.3,
        "exposure": 0.8,
        "exposure_jitter": 0.05,
        "white_balance_jitter": 0.01,
        "model": "x = ...",
        "noise_domain": "linear",
        "future_key": [1, 2],
    }
    doc = yaml.safe_load((cap / "capture.yaml").read_text())
    doc["metadata"] = {"sensor": block}
    (cap / "capture.yaml").write_text(yaml.safe_dump(doc))
    assert validate(cap / "capture.yaml", capsys)[0] == 0
    assert open_capture(cap).metadata["sensor"]["vignetting"] == 0.3


# --------------------------------------------------------------------------- huge numbers


@pytest.mark.parametrize(
    "old, new, needle",
    [
        ("- 1.0\n", f"- {HUGE}\n", "orientation"),
        ("time: 0.5", f"time: {HUGE}", "time"),
        ("time: 0.5", "time: .inf", "time"),
        ("cx: 31.5", "cx: 1.0e+308", "cx"),
        ("cy: 23.5", "cy: -200.0", "cy"),  # principal point 4 image heights away
        ("fx: 60.0", "fx: 1.0e-05", "fx"),
        ("fy: 60.0", "fy: 1.0e+9", "fy"),
        ("fx: 60.0", f"fx: {HUGE}", "fx"),
        ("width: 64", f"width: {HUGE}", "width"),
        ("reference: 0", "reference: " + "9" * 5000, "integer"),  # beyond int('...') itself
    ],
    ids=lambda v: v[:24] if isinstance(v, str) else None,
)
def test_huge_and_non_finite_capture_numbers(cap, capsys, old, new, needle):
    text = (cap / "capture.yaml").read_text()
    assert old in text
    text = text.replace(old, new, 1)
    (cap / "capture.yaml").write_text(text)
    rc, err = validate(cap / "capture.yaml", capsys)
    assert rc == 2, err
    assert f"capture.yaml:{line_of(text, new.strip()[:20])}:" in err and needle in err, err
    assert len(err) < 400  # the 400 digits are not echoed


def test_bounds_accept_ordinary_intrinsics(cap):
    assert open_capture(cap).camera.fx == 60.0


def write_truth(cap: Path, truth: dict | str) -> Path:
    path = cap / "ground_truth" / "truth.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(truth if isinstance(truth, str) else yaml.safe_dump(truth))
    return path


@pytest.mark.parametrize(
    "corners",
    [
        f"[[{HUGE}, 0], [1, 0], [1, 1], [0, 1]]",
        "[[1.0e+300, 0], [1, 0], [1, 1], [0, 1]]",
        "[[.nan, 0], [1, 0], [1, 1], [0, 1]]",
        "[[true, 0], [1, 0], [1, 1], [0, 1]]",
        "[['1', 0], [1, 0], [1, 1], [0, 1]]",
    ],
)
def test_bad_truth_corners(cap, capsys, corners):
    path = write_truth(cap, f"difftex_truth: 1\nmaterial_corners: {corners}\n")
    with pytest.raises(CaptureError, match="material_corners") as info:
        open_capture(cap)
    assert info.value.path == str(path) and info.value.line == 2
    assert validate(path, capsys)[0] == 2


def test_validate_truth_alone_with_a_bad_frames_value(cap, capsys):
    path = write_truth(cap, "difftex_truth: 1\nframes: 5\n")
    rc, err = validate(path, capsys)
    assert rc == 2 and "truth.yaml:2:" in err and "frames" in err, err
    good = write_truth(cap, {"difftex_truth": 1, "frames": [{"homography": None}] * 3})
    assert validate(good, capsys)[0] == 0  # alone, any frame count is accepted
    with pytest.raises(CaptureError, match="3 frames but the capture has 4"):
        open_capture(cap)


PIPELINE = """difftex_pipeline: 1
seed: 0
stages:
  - id: select
    use: selector.hemisphere
  - id: align
    use: matcher.sift
  - id: score
    use: scorer.ncc
    with: {fraction: 0.2}
"""


@pytest.mark.parametrize(
    "old, new",
    [
        ("fraction: 0.2", f"fraction: {HUGE}"),
        ("fraction: 0.2", "fraction: .inf"),
        ("seed: 0", "seed: 18446744073709551616"),
    ],
)
def test_huge_pipeline_values(tmp_path, old, new):
    path = tmp_path / "p.yaml"
    text = PIPELINE.replace(old, new)
    path.write_text(text)
    with pytest.raises(PipelineError) as info:
        load_pipeline(path)
    assert info.value.line == line_of(text, new)


@pytest.mark.parametrize(
    "override",
    [
        f"align.ratio={HUGE}",
        "align.ratio=.nan",
        "align.ratio=1e999",
        "seed=18446744073709551616",
        "seed=" + "9" * 5000,
        "select.count=" + HUGE,
    ],
)
def test_huge_overrides_are_refused_like_the_yaml(tmp_path, override):
    path = tmp_path / "p.yaml"
    path.write_text(PIPELINE)
    with pytest.raises(PipelineError) as info:
        load_pipeline(path, overrides=[override])
    assert str(info.value).startswith(f"--set {override[:30]}")
    assert load_pipeline(path, overrides=["seed=9223372036854775807"]).seed == 2**63 - 1


def test_exponents_without_a_dot_are_numbers(tmp_path):
    """``1e308`` is a float (as in YAML 1.2 and JSON), so it is refused for its size, not for
    being text; and an ordinary ``2e-1`` is accepted as the number it is."""
    path = tmp_path / "p.yaml"
    path.write_text(PIPELINE.replace("fraction: 0.2", "fraction: 2e-1"))
    assert loads_yaml("a: [1e308, 1.5e3, -2E-3, 1_0e2, 12, 1e, e5]") == {
        "a": [1e308, 1500.0, -0.002, 1000.0, 12, "1e", "e5"]
    }
    load_pipeline(path)
    with pytest.raises(PipelineError) as info:
        load_pipeline(path, overrides=["align.ratio=1e308"])
    assert "must be <=" in str(info.value) and "string" not in str(info.value), str(info.value)
    assert yaml.safe_load("a: 1e3") == {"a": "1e3"}  # PyYAML's own loader is left as it is


# --------------------------------------------------------------------------- environment


@pytest.mark.parametrize("value", ["inf", "nan", "-1", "lots", "1e400"])
def test_bad_frame_cache_variable_is_refused_naming_it(cap, monkeypatch, capsys, value):
    monkeypatch.setenv("DIFFTEX_FRAME_CACHE_MB", value)
    with pytest.raises(CaptureError, match="DIFFTEX_FRAME_CACHE_MB") as info:
        open_capture(cap)
    assert info.value.path == "DIFFTEX_FRAME_CACHE_MB"
    rc, err = validate(cap / "capture.yaml", capsys)
    assert rc == 2 and err.count("DIFFTEX_FRAME_CACHE_MB") >= 2


def test_frame_cache_variable_zero_turns_the_cache_off(cap, monkeypatch):
    monkeypatch.setenv("DIFFTEX_FRAME_CACHE_MB", "0")
    capture = open_capture(cap)
    capture.load(1)
    assert len(capture._decoded) == 0
    monkeypatch.delenv("DIFFTEX_FRAME_CACHE_MB")
    capture.load(1)
    assert list(capture._decoded) == [1]


# --------------------------------------------------------------------------- YAML size


def test_values_counted_from_events_match_the_node_count():
    text = "a: &x [1, 2, {b: 3}]\nc: [*x, *x]\nd: &y 7\ne: *y\n"
    loader = _MarkingLoader(text, "t")
    size = _expanded_size(loader.get_single_node(), 10**6)
    loader.dispose()
    # root, a, [1, 2, {b: 3}] (6), c, [*x, *x] (1 + 2 x 6), d, 7, e, *y
    assert size == 1 + 1 + 6 + 1 + 13 + 4
    assert _count_values(text, size) is None
    assert _count_values(text, size - 1) is not None


def test_laughs_are_refused_before_composition():
    parts = ["&a0 [q, q, q, q, q, q, q, q, q, q]"] + [
        f"&a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)
    ]
    with pytest.raises(YamlError, match=f"more than {MAX_YAML_VALUES} values"):
        loads_yaml("[" + ", ".join(parts) + "]", "laughs.yaml")


def peak_rss_mb(argv: list[str]) -> tuple[int, float, str]:
    """Exit status, peak RSS (MB) and stderr of ``argv`` as the only child of a fresh wrapper."""
    wrapper = (
        "import json, resource, subprocess, sys; p = subprocess.run(sys.argv[1:], "
        "capture_output=True, text=True); print(json.dumps([p.returncode, "
        "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, p.stderr]))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", wrapper, *argv],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "DIFFTEX_CACHE_DIR": "/nonexistent"},
    )
    rc, kb, err = json.loads(proc.stdout)
    return rc, kb / 1024, err


@pytest.mark.slow
def test_a_six_megabyte_document_of_three_million_values_is_refused_in_bounded_memory(cap):
    text = (
        (cap / "capture.yaml").read_text()
        + "metadata:\n  x: ["
        + ",".join(["1"] * 3_000_000)
        + "]\n"
    )
    (cap / "capture.yaml").write_text(text)
    rc, peak, err = peak_rss_mb(
        [sys.executable, "-m", "difftex", "validate", str(cap / "capture.yaml")]
    )
    assert rc == 2 and f"more than {MAX_YAML_VALUES} values" in err, err
    assert f"capture.yaml:{line_of(text, '  x: [')}:" in err
    assert peak < 400, peak  # the node tree alone took 2.3 GB


# --------------------------------------------------------------------------- orientation logs


def test_log_rows_shorter_than_the_header_name_the_line(tmp_path):
    path = tmp_path / "short.csv"
    path.write_text(
        "# exported\ntimestamp_ns,x,y,z,w\n"
        + "".join(f"{i * 10**7},0.1,0.1,0.1\n" for i in range(5))
    )
    with pytest.raises(CaptureError, match="line 3 .*fewer fields than the header") as info:
        read_log(path)
    assert (info.value.path, info.value.line) == (str(path), 3)


def test_a_log_field_over_the_csv_limit_names_the_line(tmp_path):
    path = tmp_path / "field.csv"
    path.write_text("timestamp_ns,x,y,z,w\n0,0,0,0,1\n\n1" + "2" * 200_000 + ",0,0,0,1\n")
    with pytest.raises(CaptureError, match="not valid CSV at line 4") as info:
        read_log(path)
    assert info.value.line == 4
    path.write_text("1" * (2 << 20))  # no newline at all: one line is read only so far
    with pytest.raises(CaptureError, match="line 1 .* longer than"):
        read_log(path)


def test_a_log_that_is_a_fifo_or_a_device_is_refused_unread(tmp_path, capsys):
    fifo = tmp_path / "log.fifo"
    os.mkfifo(fifo)
    for path, what in ((fifo, "FIFO"), (Path("/dev/zero"), "device")):
        with pytest.raises(CaptureError, match=what) as info:
            read_log(path)
        assert info.value.path == str(path)
    photos = tmp_path / "photos"
    photos.mkdir()
    assert main(["import", str(photos), "--out", str(tmp_path / "out"), "--log", str(fifo)]) == 2


def test_a_streamed_log_reads_as_before(tmp_path):
    """Decimal commas with ';', a header, a blank line and one bad row: the same samples."""
    path = tmp_path / "semi.csv"
    rows = [
        f"{i * 20};0,0;0,0;{0.1 * (i % 2):.1f};{(1 - (0.1 * (i % 2)) ** 2) ** 0.5:.6f}"
        for i in range(6)
    ]
    path.write_text(
        "timestamp(ms);x;y;z;w\n"
        + "\n".join(rows[:3])
        + "\n\nbad;row\n"
        + "\n".join(rows[3:])
        + "\n"
    )
    lg = read_log(path)
    assert lg.dropped_rows == 1
    assert lg.times.tolist() == pytest.approx([0.0, 0.02, 0.04, 0.06, 0.08, 0.1])
    assert lg.quaternions[1] == pytest.approx([0.994987, 0.0, 0.0, 0.1], abs=1e-6)


def test_import_options_that_no_capture_can_use(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for flag in (
        ["--sensor-width-mm", "nan"],
        ["--sensor-width-mm", "-3"],
        ["--time-offset", "inf"],
        ["--hfov", "nan"],
    ):
        assert main(["import", str(photos), "--out", str(tmp_path / "o"), *flag]) == 2, flag


@pytest.mark.parametrize(
    "text, tag",
    [
        ("a: !!timestamp 2001-12-14 x", "timestamp"),
        ("a: !!timestamp 2001-13-45", "timestamp"),
        ("a: !!float abc", "float"),
        ("a: [1, !!float .]", "float"),
        ("a: {b: !!bool maybe}", "bool"),
        ("a: !!map [1]", "map"),
        ("a: !!seq {b: 1}", "seq"),
        ("a: !!int", "int"),  # an empty value: IndexError in PyYAML's int constructor
    ],
)
def test_a_value_that_does_not_fit_its_explicit_tag_is_a_yaml_error(text, tag):
    """PyYAML's constructors raise plain ValueError / KeyError / TypeError / IndexError /
    AttributeError for these (an internal error, exit 1, before): each is a YamlError at the
    value."""
    with pytest.raises(YamlError) as info:
        loads_yaml(text, "f.yaml")
    assert f"does not fit its tag '{tag}'" in str(info.value)
    assert info.value.line == 1 and info.value.column == text.index("!!") + 1


def test_an_int_tag_on_text_says_so():
    with pytest.raises(YamlError) as info:
        loads_yaml("a: !!int abc", "f.yaml")
    assert "'abc' is not an integer" in str(info.value)
