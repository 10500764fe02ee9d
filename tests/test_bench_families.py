"""Scene families in suite files (vary + seeds): deterministic expansion, the split filter,
file:line errors for bad vary keys, split tables in summary.md, and the shipped held-out
suites (docs/bench.md, "Scene families")."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from difftex.bench.families import family_rng
from difftex.bench.suite import SuiteError, load_suite

ROOT = Path(__file__).resolve().parent.parent
HEADER = "difftex_suite: 1\n"

FAMILY = """
scenes:
  - scene: ROOT/scenes/studio.yaml
    name: tiles
    set: {camera.width: 320, camera.height: 240}
    vary:
      material.specular.roughness: {uniform: [0.05, 0.3]}
      camera.jpeg_quality: {choice: [null, 85, 90, 95]}
      camera.read_noise: {log_uniform: [0.001, 0.01]}
      imu.yaw_bias_deg: {uniform: [-4, 4]}
    seeds: {train: [1, 2, 3], heldout: [101, 102]}
  - ROOT/scenes/two_materials.yaml
pipelines: [ROOT/pipelines/numpy.yaml]
expect:
  - scene: tiles
    max: {diffuse_mse: 10}
"""


def write_suite(tmp_path: Path, body: str, name: str = "suite.yaml") -> Path:
    path = tmp_path / name
    path.write_text(HEADER + body.replace("ROOT", str(ROOT)))
    return path


def test_family_expands_one_scene_per_seed(tmp_path):
    suite = load_suite(write_suite(tmp_path, FAMILY))
    names = [i.name for i in suite.inputs]
    assert names == [
        "tiles-s1",
        "tiles-s2",
        "tiles-s3",
        "tiles-s101",
        "tiles-s102",
        "two_materials",
    ]
    members = suite.inputs[:5]
    assert [i.split for i in members] == ["train"] * 3 + ["heldout"] * 2
    assert {i.family for i in members} == {"tiles"} and suite.inputs[5].family is None
    for inp, seed in zip(members, (1, 2, 3, 101, 102)):
        assert inp.sets["seed"] == seed
        assert inp.sets["camera.width"] == 320  # the entry's own set stays
        r = inp.sets["material.specular.roughness"]
        assert 0.05 <= r <= 0.3
        assert inp.sets["camera.jpeg_quality"] in (None, 85, 90, 95)
        assert 0.001 <= inp.sets["camera.read_noise"] <= 0.01
        assert -4 <= inp.sets["imu.yaw_bias_deg"] <= 4
    # a different draw per seed
    assert len({i.sets["material.specular.roughness"] for i in members}) == 5
    assert len({i.sets["imu.yaw_bias_deg"] for i in members}) == 5
    # the expectation names the family: it applies to every member, not to two_materials
    combos = suite.combinations()
    assert [len(suite.expectations_for(c)) for c in combos] == [1, 1, 1, 1, 1, 0]


def test_draws_are_deterministic_and_follow_the_stable_hash(tmp_path):
    path = write_suite(tmp_path, FAMILY)
    first = [i.sets for i in load_suite(path).inputs]
    assert [i.sets for i in load_suite(path).inputs] == first
    # the draws are the documented Generator's, in the order the suite writes the keys
    rng = family_rng("tiles", 101)
    expected_r = float(f"{rng.uniform(0.05, 0.3):.6g}")
    assert first[3]["material.specular.roughness"] == expected_r
    # and do not depend on Python's per-process hash salt
    code = (
        "import json, sys; from difftex.bench.suite import load_suite; "
        "print(json.dumps([i.sets for i in load_suite(sys.argv[1]).inputs]))"
    )
    for hash_seed in ("1", "12345"):
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        out = subprocess.run(
            [sys.executable, "-c", code, str(path)],
            env=env,
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        assert json.loads(out.strip().splitlines()[-1]) == first


def test_another_family_name_draws_other_values(tmp_path):
    a = load_suite(write_suite(tmp_path, FAMILY)).inputs[0].sets
    renamed = FAMILY.replace("name: tiles", "name: tiles2").replace("scene: tiles", "scene: tiles2")
    b = load_suite(write_suite(tmp_path, renamed)).inputs[0].sets
    assert a["seed"] == b["seed"] == 1
    assert a["material.specular.roughness"] != b["material.specular.roughness"]


def test_split_filter(tmp_path):
    suite = load_suite(write_suite(tmp_path, FAMILY))
    assert [i.name for i in suite.select_split("heldout").inputs] == ["tiles-s101", "tiles-s102"]
    assert [i.name for i in suite.select_split("train").inputs] == [
        "tiles-s1",
        "tiles-s2",
        "tiles-s3",
    ]
    assert suite.select_split("all") is suite
    assert [c.id for c in suite.select_split("heldout").combinations()] == [
        "tiles-s101__numpy",
        "tiles-s102__numpy",
    ]
    plain = load_suite(ROOT / "suites" / "quick.yaml")
    with pytest.raises(SuiteError, match="no heldout scenes"):
        plain.select_split("heldout")
    with pytest.raises(SuiteError, match="unknown split"):
        suite.select_split("test")


BAD_FAMILIES = [
    # a vary key the scene schema does not know: at the key's own line
    (
        "      camera.read_noise: {log_uniform: [0.001, 0.01]}",
        "      camera.read_nois: {log_uniform: [0.001, 0.01]}",
        10,
        "unknown key 'read_nois' in camera",
    ),
    # a range the schema refuses (roughness at most 1)
    (
        "{uniform: [0.05, 0.3]}",
        "{uniform: [2.0, 3.0]}",
        8,
        "roughness must be <= 1",
    ),
    (
        "{uniform: [0.05, 0.3]}",
        "{gaussian: [0.05, 0.3]}",
        8,
        "must be one of {uniform",
    ),
    ("{uniform: [0.05, 0.3]}", "{uniform: [0.3, 0.05]}", 8, "lo <= hi"),
    ("{log_uniform: [0.001, 0.01]}", "{log_uniform: [0, 0.01]}", 10, "must be positive"),
    ("heldout: [101, 102]", "heldout: [101, 2]", 12, "seed 2 is listed twice"),
    ("heldout: [101, 102]", "holdout: [101, 102]", 12, "unknown key 'holdout'"),
    ("    seeds: {train: [1, 2, 3], heldout: [101, 102]}\n", "", 7, "'vary:' needs 'seeds:'"),
    ("      imu.yaw_bias_deg: {uniform: [-4, 4]}", "      seed: {uniform: [1, 4]}", 11, "seed"),
]


@pytest.mark.parametrize("old,new,line,fragment", BAD_FAMILIES)
def test_bad_family_fails_at_file_line(tmp_path, old, new, line, fragment):
    assert old in FAMILY
    path = write_suite(tmp_path, FAMILY.replace(old, new))
    with pytest.raises(SuiteError) as err:
        load_suite(path)
    text = str(err.value)
    assert fragment in text
    assert text.startswith(f"{path}:{line}:"), text


def test_validate_command_reports_a_bad_vary_key(tmp_path, capsys):
    from difftex.cli import main

    body = FAMILY.replace("camera.jpeg_quality:", "camera.jpeg_qualty:")
    path = write_suite(tmp_path, body)
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:9:" in err and "jpeg_qualty" in err


# --------------------------------------------------------------------------- results, tables


def _row(scene, split, pipeline, value, status="ok"):
    return {
        "id": f"{scene}__{pipeline}",
        "scene": scene,
        "split": split,
        "pipeline": pipeline,
        "frames": None,
        "status": status,
        "error": None,
        "metrics": {"diffuse_mse": value},
        "stages": [{"id": "align", "seconds": 1.0, "cached": False}],
        "seconds_total": 2.0,
        "peak_rss_mb": 100.0,
        "frames_selected": 10,
        "frames_kept": 3,
    }


def test_summary_gives_held_out_tables_first_with_means():
    from difftex.bench.summary import summary_lines

    runs = [
        _row("f-s1", "train", "naive", 9.0),
        _row("f-s1", "train", "default", 3.0),
        _row("f-s101", "heldout", "naive", 12.0),
        _row("f-s101", "heldout", "default", 4.0),
        _row("f-s102", "heldout", "naive", 8.0),
        _row("f-s102", "heldout", "default", 1.0, status="failed"),
    ]
    results = {
        "name": "x",
        "description": "",
        "suite": "s.yaml",
        "seconds": 1.0,
        "started": "now",
        "settings": {"cache": True, "executor": "serial", "split": "all"},
        "machine": {"hostname": "h", "cpus": 2, "python": "3", "opencv": "5"},
        "runs": runs,
        "checks": [],
    }
    lines = summary_lines(results)
    start = lines.index("## diffuse_mse (lower is better)")
    section = lines[start : lines.index("## Time and memory")]
    held, train = section.index("**held-out scenes**"), section.index("**train scenes**")
    assert held < train
    assert section[held + 2] == "| pipeline | f-s101 | f-s102 | mean |"
    assert section[held + 4] == "| naive | 12.0 | **8.00** | 10.0 |"
    assert section[held + 5] == "| default | **4.00** | failed | - |"  # a failed run: no mean
    assert section[train + 2] == "| pipeline | f-s1 | mean |"
    assert section[train + 5] == "| default | **3.00** | 3.00 |"


def test_results_rows_and_csv_carry_the_split(tmp_path):
    from difftex.bench.results import build_results, csv_columns, write_results_csv

    suite = load_suite(write_suite(tmp_path, FAMILY))
    combos = suite.combinations()
    captures = {i.name: {"capture": "c", "seconds": 0.0} for i in suite.inputs}
    results = build_results(suite, combos, {}, captures, tmp_path, {}, "now", 0.0)
    assert [r["split"] for r in results["runs"]] == ["train"] * 3 + ["heldout"] * 2 + [None]
    assert results["inputs"][3]["split"] == "heldout"
    assert results["inputs"][3]["family"] == "tiles"
    assert csv_columns(results["runs"])[:3] == ["id", "scene", "split"]
    write_results_csv(results, tmp_path / "r.csv")
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert lines[4].startswith("tiles-s101__numpy,tiles-s101,heldout,numpy,")


# --------------------------------------------------------------------------- shipped suites

SHARED = ROOT.parent / "shared" / "data"


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data (the real assets) is absent")
@pytest.mark.parametrize("name,size", [("heldout", (960, 720)), ("heldout-small", (480, 360))])
def test_heldout_suites_load(name, size):
    suite = load_suite(ROOT / "suites" / f"{name}.yaml")
    assert [p.name for p in suite.pipelines] == ["naive", "oracle", "oracle-all", "default", "best"]
    families = list(dict.fromkeys(i.family for i in suite.inputs))
    assert len(families) == 6 and None not in families
    assert [i.split for i in suite.inputs] == ["train", "heldout"] * 6
    assert [i.sets["seed"] for i in suite.inputs] == [1, 101] * 6
    for inp in suite.inputs:
        assert inp.path.parent == ROOT / "scenes" / "families"
        assert -4 <= inp.sets["imu.yaw_bias_deg"] <= 4
        assert 0.8 <= inp.sets["imu.noise_deg"] <= 1.6
    # the scene files' own sizes, or the small suite's overrides
    sizes = {
        i.family: (i.sets.get("camera.width"), i.sets.get("camera.height")) for i in suite.inputs
    }
    if name == "heldout":
        assert sizes.pop("printed_page_office") == (1280, 960)
        assert set(sizes.values()) == {(None, None)}  # 960x720 from the scene files
    else:
        assert set(sizes.values()) == {size}
        assert {i.sets["trajectory.frames"] for i in suite.inputs} == {19}
    # the standard suite's glob does not pick up the family scenes
    standard = load_suite(ROOT / "suites" / "standard.yaml")
    assert not any("families" in str(i.path) for i in standard.inputs)


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data (the real assets) is absent")
def test_family_scene_files_are_full_size():
    from difftex.simulator.scene import load_scene

    for path in sorted((ROOT / "scenes" / "families").glob("*.yaml")):
        scene = load_scene(path)
        assert (scene.camera.width, scene.camera.height) == (960, 720), path
        assert scene.trajectory.frames == 39 and scene.render.spp >= 32, path
