"""Safe YAML loading that remembers where every value came from.

Pipelines, captures, scenes and suites are all YAML written by people, so every error must point
at ``file:line:column``. :func:`load_yaml` uses PyYAML's safe loader (no python tags), refuses
duplicate keys (PyYAML silently keeps the last), and returns plain dicts/lists whose containers
remember the position of each key and item. :class:`Node` helpers then validate against that.
"""

from __future__ import annotations

import difflib
import math
import re
import reprlib
import stat
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from .errors import YamlError

#: larger YAML files are refused unread (a capture.yaml of 100k frames is about 15 MB)
MAX_YAML_BYTES = 64 * 1024 * 1024
#: the largest integer a difftex YAML value may hold (numpy's and OpenCV's int64)
INT64_MAX = 2**63 - 1
#: refuse documents whose aliases expand to more values than this ("billion laughs"): every
#: consumer walks the expanded tree, so a few hundred bytes could otherwise take hours
MAX_YAML_VALUES = 2_000_000


class MarkedDict(dict):
    """A dict that knows the (line, column) of itself, of each key and of each value."""

    mark: tuple[int, int] = (0, 0)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.key_marks: dict[Any, tuple[int, int]] = {}
        self.value_marks: dict[Any, tuple[int, int]] = {}


class MarkedList(list):
    """A list that knows the (line, column) of itself and of each item."""

    mark: tuple[int, int] = (0, 0)

    def __init__(self, *args):
        super().__init__(*args)
        self.item_marks: list[tuple[int, int]] = []


def _pos(node) -> tuple[int, int]:
    return (node.start_mark.line + 1, node.start_mark.column + 1)


class _MarkingConstructor:
    """The constructor half of difftex's loaders (a mixin): builds Marked containers and refuses
    duplicate keys. :class:`_MarkingLoader` puts it on PyYAML's pure-Python parser,
    :class:`_CMarkingLoader` on libyaml's; both share one constructor and resolver table."""

    _filename: str

    def construct_yaml_map(self, node):
        data = MarkedDict()
        data.mark = _pos(node)
        yield data
        self.flatten_mapping(node)
        for key_node, value_node in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError:
                line, col = _pos(key_node)
                raise YamlError(
                    "a mapping key must be a plain value",
                    self._filename,
                    line,
                    col,
                    fix="use a string key",
                ) from None
            if key in data:
                line, col = _pos(key_node)
                first = data.key_marks[key]
                raise YamlError(
                    f"duplicate key {key!r} (first at line {first[0]})",
                    self._filename,
                    line,
                    col,
                    fix="keep only one of them",
                )
            data[key] = self.construct_object(value_node, deep=True)
            data.key_marks[key] = _pos(key_node)
            data.value_marks[key] = _pos(value_node)

    def flatten_mapping(self, node):
        # Merge keys ('<<') may supply keys that the mapping then overrides: that is not a
        # duplicate. PyYAML puts merged pairs first; keep the last merged value of each key that
        # no explicit key overrides, so construct_yaml_map sees only explicit repeats.
        n_explicit = sum(1 for k, _ in node.value if k.tag != "tag:yaml.org,2002:merge")
        super().flatten_mapping(node)
        split = len(node.value) - n_explicit
        merged, explicit = node.value[:split], node.value[split:]

        def ident(key_node):
            return (
                (key_node.tag, key_node.value)
                if isinstance(key_node, yaml.ScalarNode)
                else id(key_node)
            )

        taken = {ident(k) for k, _ in explicit}
        kept = []
        for key_node, value_node in reversed(merged):
            if ident(key_node) not in taken:
                taken.add(ident(key_node))
                kept.append((key_node, value_node))
        node.value = list(reversed(kept)) + explicit

    def construct_yaml_int(self, node):
        try:
            return super().construct_yaml_int(node)
        except ValueError:
            line, col = _pos(node)
            if not node.value.lstrip("+-").replace("_", "").isdigit():  # e.g. `!!int abc`
                raise YamlError(
                    f"{_short_repr(node.value)} is not an integer",
                    self._filename,
                    line,
                    col,
                    fix="write an integer, or drop the !!int tag",
                ) from None
            # more digits than Python converts (sys.get_int_max_str_digits)
            raise YamlError(
                f"integer of {len(node.value)} characters is too long",
                self._filename,
                line,
                col,
                fix="write a number that fits in 64 bits",
            ) from None

    def construct_object(self, node, deep=False):
        """An explicit tag whose value does not fit it (``!!float abc``, ``!!bool maybe``,
        ``!!timestamp 2001-13-45``, ``!!map [1]``) makes PyYAML's constructors raise plain
        Python errors: each becomes a :class:`YamlError` at the node."""
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError):
            line, col = _pos(node)
            raise YamlError(
                f"the value does not fit its tag {node.tag.rsplit(':', 1)[-1]!r}",
                self._filename,
                line,
                col,
                fix="write a plain value, or drop the explicit '!!' tag",
            ) from None

    def construct_yaml_seq(self, node):
        data = MarkedList()
        data.mark = _pos(node)
        yield data
        for child in node.value:
            data.append(self.construct_object(child, deep=True))
            data.item_marks.append(_pos(child))


class _MarkingLoader(_MarkingConstructor, yaml.SafeLoader):
    """SafeLoader that builds Marked containers and refuses duplicate keys."""

    def __init__(self, stream, filename: str):
        super().__init__(stream)
        self._filename = filename


_MarkingLoader.add_constructor("tag:yaml.org,2002:map", _MarkingLoader.construct_yaml_map)
_MarkingLoader.add_constructor("tag:yaml.org,2002:seq", _MarkingLoader.construct_yaml_seq)
_MarkingLoader.add_constructor("tag:yaml.org,2002:int", _MarkingLoader.construct_yaml_int)
# YAML 1.1 reads ``1e308`` and ``1.5e3`` (an exponent without a dot or a sign) as strings; users
# write them as numbers (YAML 1.2 and JSON do), so they resolve as floats here too. The class gets
# its own copy of the resolver table: SafeLoader's is shared by every PyYAML user in the process.
_MarkingLoader.yaml_implicit_resolvers = {
    first: list(resolvers) for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_MarkingLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)

#: documents nested deeper than this are read by :class:`_MarkingLoader` only (see below)
_C_MAX_DEPTH = 50
#: documents holding one of these are read by :class:`_MarkingLoader` only (see below)
_PURE_ONLY_CHARACTERS = ("\t", "\ufeff", "?", "%")
#: ... and so are those with a block scalar's header followed by a '#' ('|#', '>-#')
_BLOCK_HEADER_COMMENT = re.compile(r"[|>][-+0-9]*#")


class _PureOnly(Exception):
    """Raised by :class:`_CMarkingLoader` for a document that only :class:`_MarkingLoader` reads
    as difftex always has: one nested deeper than _C_MAX_DEPTH, or holding an empty value."""


if yaml.__with_libyaml__:

    class _CMarkingLoader(
        _MarkingConstructor,
        yaml.composer.Composer,
        yaml.cyaml.CParser,
        yaml.constructor.SafeConstructor,
        yaml.resolver.Resolver,
    ):
        """:class:`_MarkingLoader` on libyaml's scanner and parser: a truth.yaml with its
        per-frame matrices loads three to four times faster. The nodes are composed by PyYAML's
        own Python :class:`~yaml.composer.Composer` from libyaml's events, then resolved and
        constructed with :class:`_MarkingLoader`'s very tables, so a document reads the same,
        marks included.

        Where libyaml and PyYAML's own parser disagree, :func:`loads_yaml` reads with
        :class:`_MarkingLoader` instead: after any error (so it is reported with the usual
        message, line and column); a document holding a tab, a byte order mark, a ``?``, a
        ``%`` or a ``|#`` (libyaml accepts tabs, ``?`` inside ``[...]``/``{...}`` scalars and
        ``#`` right after a block scalar's or a directive's header, which PyYAML refuses, and
        counts a BOM as a column); an empty value such as ``key:`` (libyaml marks it at the
        next token, PyYAML at the indicator before it); and nesting deeper than _C_MAX_DEPTH,
        so that how deep a document may nest before Python's recursion limit stays the pure
        loader's (these two raise :class:`_PureOnly`)."""

        def __init__(self, stream, filename: str):
            yaml.cyaml.CParser.__init__(self, stream)
            yaml.composer.Composer.__init__(self)
            yaml.constructor.SafeConstructor.__init__(self)
            yaml.resolver.Resolver.__init__(self)
            self._filename = filename
            self._depth = 0

        def compose_scalar_node(self, anchor):
            event = self.peek_event()
            if not event.value and not event.style:  # an empty plain scalar: an empty value
                raise _PureOnly
            return super().compose_scalar_node(anchor)

        def compose_sequence_node(self, anchor):
            self._descend()
            node = super().compose_sequence_node(anchor)
            self._depth -= 1
            return node

        def compose_mapping_node(self, anchor):
            self._descend()
            node = super().compose_mapping_node(anchor)
            self._depth -= 1
            return node

        def _descend(self):
            self._depth += 1
            if self._depth > _C_MAX_DEPTH:
                raise _PureOnly

    # the very same tables (not copies): both loaders resolve and construct alike
    _CMarkingLoader.yaml_constructors = _MarkingLoader.yaml_constructors
    _CMarkingLoader.yaml_multi_constructors = _MarkingLoader.yaml_multi_constructors
    _CMarkingLoader.yaml_implicit_resolvers = _MarkingLoader.yaml_implicit_resolvers
    _CMarkingLoader.yaml_path_resolvers = _MarkingLoader.yaml_path_resolvers
else:  # PyYAML without libyaml: the pure-Python loader reads everything
    _CMarkingLoader = None


def _expanded_size(root, limit: int) -> int:
    """How many values the node graph ``root`` expands to, counting each alias in full; stops
    counting past ``limit``. Shared nodes are sized once (memo), so this is linear in the file."""
    sizes: dict[int, int] = {}
    open_: set[int] = set()  # on the current path: an edge back to one is a cycle (counted 0;
    stack = [(root, False)]  # the constructor refuses recursive nodes)
    while stack:
        node, done = stack.pop()
        if id(node) in sizes or (not done and id(node) in open_):
            continue
        children = (
            []
            if isinstance(node, yaml.ScalarNode)
            else (
                [n for pair in node.value for n in pair]
                if isinstance(node, yaml.MappingNode)
                else list(node.value)
            )
        )
        if done:
            open_.discard(id(node))
            sizes[id(node)] = min(limit + 1, 1 + sum(sizes.get(id(c), 0) for c in children))
            continue
        open_.add(id(node))
        stack.append((node, True))
        stack.extend((c, False) for c in children if id(c) not in sizes)
    return sizes[id(root)]


def _count_values(text: str, limit: int) -> tuple[int, int] | None:
    """(line, column) of the value at which the event stream of ``text`` has expanded to more
    than ``limit`` values (aliases counted in full), or None if it stays within.

    Counted from parser events, before any node exists, so refusing a large document costs
    little memory; libyaml's parser makes it about 1.5 us per value (PyYAML's own parser, used
    without libyaml, about 25 us). A syntax error ends the count: the full loader reports it."""
    parser = yaml.cyaml.CParser(text) if yaml.__with_libyaml__ else yaml.SafeLoader(text)
    total = 0
    starts: list[tuple[int, str | None]] = []  # per open collection: total at its start, anchor
    sizes: dict[str, int] = {}  # anchor -> expanded size of its node
    try:
        while True:
            event = parser.get_event()
            if event is None or isinstance(event, yaml.StreamEndEvent):
                return None
            if isinstance(event, yaml.ScalarEvent):
                total += 1
                if event.anchor is not None:
                    sizes[event.anchor] = 1
            elif isinstance(event, yaml.AliasEvent):
                total += sizes.get(event.anchor, 0)  # an open (recursive) anchor: refused later
            elif isinstance(event, yaml.CollectionStartEvent):
                starts.append((total, event.anchor))
                total += 1
            elif isinstance(event, yaml.CollectionEndEvent) and starts:
                start, anchor = starts.pop()
                if anchor is not None:
                    sizes[anchor] = total - start
            if total > limit:
                mark = event.start_mark
                return (mark.line + 1, mark.column + 1) if mark else (None, None)
    except Exception:  # noqa: BLE001 - any parser failure is reported by the full loader
        return None
    finally:
        if hasattr(parser, "dispose"):
            parser.dispose()


def loads_yaml(text: str, filename: str = "<string>") -> Any:
    """Parse YAML text; errors name ``filename`` and the line."""
    try:
        # every value takes at least one character: only aliases let a shorter text hold more
        where = (
            _count_values(text, MAX_YAML_VALUES)
            if "*" in text or len(text) > MAX_YAML_VALUES
            else None
        )
        if where is not None:
            raise YamlError(
                f"the document holds or expands to more than {MAX_YAML_VALUES} values",
                filename,
                *where,
                fix="split the data, or write aliases ('*') out instead of nesting them",
            )
        loaders = (_MarkingLoader,)
        if (
            _CMarkingLoader is not None
            and isinstance(text, str)  # (bytes: the pure reader detects their encoding)
            and not any(c in text for c in _PURE_ONLY_CHARACTERS)
            and not ("#" in text and _BLOCK_HEADER_COMMENT.search(text))
        ):
            yaml.reader.Reader(text)  # the pure reader's character check, as below
            loaders = (_CMarkingLoader, _MarkingLoader)
        for loader_class in loaders:
            loader = loader_class(text, filename)  # the pure one checks the characters here
            try:
                node = loader.get_single_node()
                if node is None:
                    return None
                if _expanded_size(node, MAX_YAML_VALUES) > MAX_YAML_VALUES:
                    line, col = _pos(node)
                    raise YamlError(
                        f"the document expands to more than {MAX_YAML_VALUES} values "
                        "(aliases that repeat aliases)",
                        filename,
                        line,
                        col,
                        fix="write the values out instead of nesting '*' aliases",
                    )
                return loader.construct_document(node)
            except Exception:
                if loader_class is _MarkingLoader:
                    raise
                # libyaml's loader failed, or left the document to the pure one (_PureOnly):
                # that one reads it again, and reports any error as it always has
                node = None  # not two trees of a large document at once
            finally:
                loader.dispose()
    except YamlError:
        raise
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else None
        col = mark.column + 1 if mark else None
        problem = exc.problem or exc.context or "invalid YAML"
        if "could not determine a constructor" in str(exc):
            problem = "tags such as !!python/... are not allowed"
        raise YamlError(
            f"not valid YAML: {problem}", filename, line, col, fix="fix the YAML syntax"
        ) from None
    except yaml.reader.ReaderError as exc:
        line = text.count("\n", 0, max(exc.position, 0)) + 1 if isinstance(text, str) else None
        code = exc.character if isinstance(exc.character, int) else ord(exc.character)
        raise YamlError(
            f"not valid YAML: {exc.reason} (character U+{code:04X})",
            filename,
            line,
            fix="remove that character",
        ) from None
    except yaml.YAMLError as exc:
        raise YamlError(f"not valid YAML: {exc}", filename, fix="fix the YAML syntax") from None
    except RecursionError:
        raise YamlError("YAML nested too deeply", filename, fix="flatten the document") from None


def load_yaml(path: str | Path) -> Any:
    """Read and parse a YAML file; a missing or unreadable file is a :class:`YamlError`."""
    path = Path(path)
    try:
        info = path.stat()
        if stat.S_ISDIR(info.st_mode):
            raise IsADirectoryError
        if not stat.S_ISREG(info.st_mode):  # a FIFO or device would block or never end
            raise YamlError("is not a regular file", path, fix="name a .yaml file")
        if info.st_size > MAX_YAML_BYTES:
            raise YamlError(
                f"file is too large for a difftex YAML file ({info.st_size} bytes)",
                path,
                fix=f"keep it under {MAX_YAML_BYTES // 2**20} MB",
            )
        raw = path.read_bytes()
    except FileNotFoundError:
        raise YamlError("file not found", path, fix="check the path") from None
    except IsADirectoryError:
        raise YamlError(
            "is a directory, not a YAML file", path, fix="name the .yaml file"
        ) from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        raise YamlError(
            f"cannot read file: {getattr(exc, 'strerror', None) or exc}",
            path,
            fix="check the path and permissions",
        ) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise YamlError("not UTF-8 text", path, fix="save the file as UTF-8") from None
    return loads_yaml(text, str(path))


def did_you_mean(word: str, options: Iterable[str]) -> str:
    """A ' (did you mean X?)' suffix, or ''."""
    close = difflib.get_close_matches(str(word), [str(o) for o in options], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


class Node:
    """A view on a YAML mapping that validates keys and values with file:line:column errors.

    ``Node(data, path, context)`` wraps a MarkedDict; ``context`` is a dotted name used in
    messages ("stages[2].with").
    """

    def __init__(
        self,
        data: Any,
        path: str | Path,
        context: str = "",
        mark: tuple[int, int] | None = None,
        error: type[YamlError] = YamlError,
    ):
        self.path = str(path)
        self.context = context
        self.error = error
        if not isinstance(data, dict):
            line, col = mark or getattr(data, "mark", (None, None))
            what = context or "the document"
            raise error(
                f"{what} must be a mapping, not {type_name(data)}",
                self.path,
                line,
                col,
                fix="write key: value pairs",
            )
        self.data = data
        self.mark = getattr(data, "mark", mark or (None, None))

    def key_mark(self, key) -> tuple[int | None, int | None]:
        marks = getattr(self.data, "key_marks", {})
        return marks.get(key, self.mark)

    def value_mark(self, key) -> tuple[int | None, int | None]:
        marks = getattr(self.data, "value_marks", {})
        return marks.get(key, self.key_mark(key))

    def fail(self, message: str, key=None, fix: str | None = None, at_value: bool = True):
        line, col = (
            (self.value_mark(key) if at_value else self.key_mark(key))
            if key is not None
            else self.mark
        )
        raise self.error(message, self.path, line, col, fix=fix)

    def _name(self, key) -> str:
        return f"{self.context}.{key}" if self.context else str(key)

    def check_keys(self, allowed: Iterable[str], required: Iterable[str] = ()) -> None:
        allowed = list(allowed)
        for key in self.data:
            if key not in allowed:
                self.fail(
                    f"unknown key {key!r} in {self.context or 'the document'}"
                    f"{did_you_mean(key, allowed)}",
                    key,
                    at_value=False,
                    fix="allowed keys: " + ", ".join(allowed),
                )
        for key in required:
            if key not in self.data:
                self.fail(
                    f"missing required key {key!r} in {self.context or 'the document'}",
                    fix=f"add '{key}:'",
                )

    def has(self, key) -> bool:
        return key in self.data

    def get(self, key, kind, default=..., *, minimum=None, maximum=None, choices=None):
        """The value at ``key`` checked against ``kind`` (a type, tuple of types, or 'number')."""
        if key not in self.data:
            if default is ...:
                self.fail(
                    f"missing required key {key!r} in {self.context or 'the document'}",
                    fix=f"add '{key}:'",
                )
            return default
        value = self.data[key]
        return check_value(
            value,
            kind,
            self._name(key),
            self.path,
            self.value_mark(key),
            minimum=minimum,
            maximum=maximum,
            choices=choices,
            error=self.error,
        )

    def child(self, key, default=...) -> Node | None:
        if key not in self.data:
            if default is ...:
                self.fail(f"missing required section {key!r}", fix=f"add '{key}:'")
            return default
        return Node(self.data[key], self.path, self._name(key), self.value_mark(key), self.error)

    def items_of(self, key) -> list[tuple[Any, tuple[int, int]]]:
        """The items of the list at ``key`` with their marks."""
        value = self.get(key, list)
        marks = getattr(value, "item_marks", [self.value_mark(key)] * len(value))
        return list(zip(value, marks))


def type_name(value) -> str:
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 120
_REPR.maxlevel = 3


def _short_repr(value) -> str:
    """repr() bounded in time and length (values may be huge trees built from aliases)."""
    return _REPR.repr(value)


def _short_number(value) -> str:
    """A number for a message: huge integers by their digit count, not their 400 digits."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**15:
        return f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits"
    return _short_repr(value)


_KIND_NAMES = {
    int: "an integer",
    float: "a number",
    str: "a string",
    bool: "true or false",
    list: "a list",
    dict: "a mapping",
    "number": "a number",
}


def check_value(
    value,
    kind,
    name: str,
    path: str,
    mark,
    *,
    minimum=None,
    maximum=None,
    choices=None,
    error: type[YamlError] = YamlError,
):
    """Check one value; ints are accepted where numbers are, bools never are."""
    line, col = mark if mark else (None, None)

    def fail(msg, fix=None):
        raise error(msg, path, line, col, fix=fix)

    kinds = kind if isinstance(kind, tuple) else (kind,)
    ok = False
    for k in kinds:
        if k in (float, "number"):
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                try:
                    number = float(value)
                except OverflowError:  # an integer beyond the float range
                    number = math.inf
                if not math.isfinite(number):
                    fail(
                        f"{name} must be a finite number, not {_short_number(value)}",
                        fix=f"give {name} a finite value",
                    )
                value = number
                ok = True
                break
        elif k is int:
            if isinstance(value, int) and not isinstance(value, bool):
                # numpy and OpenCV take at most 64-bit integers: larger is an OverflowError there
                if abs(value) > INT64_MAX:
                    fail(
                        f"{name} must be an integer of at most {INT64_MAX}, not "
                        f"{_short_number(value)}",
                        fix=f"give {name} a smaller value",
                    )
                ok = True
                break
        elif k is None or k is type(None):
            if value is None:
                ok = True
                break
        elif isinstance(value, k) and not (k is not bool and isinstance(value, bool)):
            ok = True
            break
    if not ok:
        want = " or ".join(_KIND_NAMES.get(k, getattr(k, "__name__", str(k))) for k in kinds)
        fail(
            f"{name} must be {want}, not {type_name(value)} ({_short_repr(value)})",
            fix=f"write {name} as {want}",
        )
    if choices is not None and value not in choices:
        fail(
            f"{name} must be one of {', '.join(map(str, choices))}, not {value!r}"
            f"{did_you_mean(value, choices)}"
        )
    if minimum is not None and isinstance(value, (int, float)) and value < minimum:
        fail(f"{name} must be >= {minimum}, not {_short_number(value)}")
    if maximum is not None and isinstance(value, (int, float)) and value > maximum:
        fail(f"{name} must be <= {maximum}, not {_short_number(value)}")
    return value
