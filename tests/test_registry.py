"""The stage registry: entry points, broken plugins, duplicate names."""

from __future__ import annotations

import warnings
from importlib import metadata

import framework_stages as fs
import pytest

from difftex.errors import PluginError
from difftex.registry import Registry
from difftex.stage import Stage


class FakeDist:
    def __init__(self, name):
        self.name = name


class FakeEP:
    def __init__(self, name, target, dist):
        self.name, self._target, self.dist = name, target, FakeDist(dist)

    def load(self):
        if isinstance(self._target, Exception):
            raise self._target
        return self._target


def with_eps(monkeypatch, eps):
    monkeypatch.setattr(metadata, "entry_points", lambda group=None: eps)


def test_builtin_stages_come_from_entry_points():
    names = Registry()
    names.load_entry_points()
    for expected in (
        "selector.hemisphere",
        "matcher.sift",
        "scorer.ncc",
        "compositor.min",
        "segmenter.floodfill",
        "fitter.annealing",
        "reprojector.warp",
    ):
        assert expected in names.names() or expected in names.broken


def test_broken_plugin_warns_once_naming_its_distribution(monkeypatch):
    with_eps(
        monkeypatch,
        [
            FakeEP("test.pick", fs.PickFrames, "good-dist"),
            FakeEP("bad.one", ImportError("no module named foo"), "bad-dist"),
            FakeEP("bad.two", ImportError("no module named foo"), "bad-dist"),
        ],
    )
    r = Registry()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r.load_entry_points()
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and "bad-dist" in messages[0] and "bad.two" in messages[0]
    assert r.names() == ["test.pick"]
    assert "bad-dist" in r.broken["bad.one"]


def test_two_distributions_with_one_stage_name_is_an_error(monkeypatch):
    with_eps(
        monkeypatch,
        [
            FakeEP("test.pick", fs.PickFrames, "one-dist"),
            FakeEP("test.pick", fs.PickFrames, "other-dist"),
        ],
    )
    with pytest.raises(PluginError, match="one-dist and other-dist"):
        Registry().load_entry_points()


def test_two_classes_with_one_name_is_an_error():
    class Twin(Stage):
        name = "test.pick"

    r = Registry()
    r.add(fs.PickFrames, "a")
    with pytest.raises(PluginError, match="PickFrames from a and .*Twin from b"):
        r.add(Twin, "b")


def test_entry_point_name_must_match_class_name(monkeypatch):
    with_eps(monkeypatch, [FakeEP("test.other", fs.PickFrames, "d")])
    r = Registry()
    with pytest.warns(RuntimeWarning, match="name='test.pick'"):
        r.load_entry_points()
    assert r.names() == []


def test_unknown_name_suggests():
    r = Registry()
    r.add(fs.PickFrames)
    assert "did you mean 'test.pick'" in r.unknown("test.pik")
