"""The stage registry: every stage, built-in or third-party, comes from the ``difftex.stages``
entry-point group.

A plugin that fails to import is skipped with one warning naming its distribution, so one broken
package never takes difftex down; two stages claiming one name is an error naming both, since
silently picking one would make a pipeline's meaning depend on install order.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from importlib import metadata

from .errors import PluginError
from .stage import Stage
from .yamlio import did_you_mean

ENTRY_POINT_GROUP = "difftex.stages"
log = logging.getLogger("difftex")


@dataclass(frozen=True)
class StageEntry:
    name: str
    cls: type[Stage]
    source: str  # distribution name (or "python" for programmatic registration)


class Registry:
    """Name -> stage class. Build with :func:`default_registry` or add classes by hand."""

    def __init__(self):
        self._entries: dict[str, StageEntry] = {}
        self.broken: dict[str, str] = {}  # entry point -> reason

    def add(self, cls: type[Stage], source: str = "python") -> None:
        if not (isinstance(cls, type) and issubclass(cls, Stage)):
            raise PluginError(
                f"{cls!r} from {source} is not a difftex Stage class",
                fix="derive it from difftex.stage.Stage",
            )
        name = cls.name
        if not name or "." not in name:
            raise PluginError(
                f"stage class {cls.__qualname__} from {source} has no 'kind.name' name",
                fix="set name = 'kind.name' on the class",
            )
        existing = self._entries.get(name)
        if existing is not None and existing.cls is not cls:
            raise PluginError(
                f"two stages are named {name!r}: {existing.cls.__module__}."
                f"{existing.cls.__qualname__} from {existing.source} and "
                f"{cls.__module__}.{cls.__qualname__} from {source}",
                fix="uninstall one of the two distributions or rename a stage",
            )
        self._entries[name] = StageEntry(name, cls, source)

    def get(self, name: str) -> type[Stage]:
        entry = self._entries.get(name)
        if entry is None:
            raise KeyError(name)
        return entry.cls

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def names(self) -> list[str]:
        return sorted(self._entries)

    def entries(self) -> list[StageEntry]:
        return [self._entries[n] for n in self.names()]

    def unknown(self, name: str) -> str:
        """Message for an unknown stage name, with a suggestion."""
        hint = did_you_mean(name, self.names())
        return f"unknown stage plugin {name!r}{hint}"

    def load_entry_points(self, group: str = ENTRY_POINT_GROUP) -> None:
        eps = metadata.entry_points(group=group)
        seen: dict[str, str] = {}
        failed: dict[str, list[str]] = {}  # distribution -> ["stage: reason", ...]
        for ep in eps:
            dist = getattr(ep.dist, "name", None) or "an unknown distribution"
            if ep.name in seen and seen[ep.name] != dist:
                raise PluginError(
                    f"two distributions register stage {ep.name!r}: {seen[ep.name]} and {dist}",
                    fix="uninstall one of them",
                )
            seen[ep.name] = dist
            try:
                cls = ep.load()
                declared = getattr(cls, "name", None)
                if declared != ep.name:
                    raise PluginError(f"its class says name={declared!r}")
            except Exception as exc:  # a broken plugin must not break difftex
                reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
                self.broken[ep.name] = f"{dist}: {reason}"
                failed.setdefault(dist, []).append(f"{ep.name} ({reason})")
                continue
            self.add(cls, dist)
        for dist, problems in failed.items():
            warnings.warn(
                f"difftex: skipping {len(problems)} stage(s) of distribution {dist} "
                f"that failed to load: " + "; ".join(problems),
                RuntimeWarning,
                stacklevel=3,
            )


_DEFAULT: Registry | None = None


def default_registry(refresh: bool = False) -> Registry:
    """The process-wide registry of installed stages (loaded once)."""
    global _DEFAULT
    if _DEFAULT is None or refresh:
        registry = Registry()
        registry.load_entry_points()
        _DEFAULT = registry
    return _DEFAULT
