"""Reading a task file's YAML safely: whatever the file holds, the result is plain data or
one :class:`~pipeline.model.errors.InputError`, quickly.

A task file is at most :data:`MAX_FILE_BYTES` of UTF-8 text.  It is read with PyYAML's safe
loader (plain data only, no Python objects), extended to refuse what the safe loader lets
through: a key given twice (YAML keeps the last one silently), collections nested deeper than
:data:`MAX_DEPTH` (PyYAML's composer recurses and would end in a RecursionError), aliases
that expand to more than :data:`MAX_VALUES` values ("billion laughs": the data is small, as
aliases are shared, but anything that walks it — an error message quoting it — is not) or
that refer to their own collection, and merge keys ``<<`` (they bring keys in from elsewhere,
so "given twice" would be ambiguous).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode
from yaml.resolver import Resolver

from pipeline.model.errors import InputError
from pipeline.model.values import key_text, shown

MAX_FILE_BYTES = 1_000_000
MAX_DEPTH = 32
MAX_VALUES = 20_000
_MERGE = "tag:yaml.org,2002:merge"


class _Refused(Exception):
    """What the loader refuses: the field (dotted path, "" for the file), the line, why."""

    def __init__(self, field: str, line: int, message: str) -> None:
        super().__init__(message)
        self.field, self.line, self.message = field, line, message


if yaml.__with_libyaml__:  # libyaml's scanner and parser (C), this module's composer
    from yaml._yaml import CParser

    class _Base(Composer, CParser, SafeConstructor, Resolver):
        """The safe loader with libyaml's parser under PyYAML's own composer (which the
        limits below extend): as fast as ``CSafeLoader``, four times the pure-Python one."""

        def __init__(self, stream: str) -> None:
            CParser.__init__(self, stream)
            Composer.__init__(self)
            SafeConstructor.__init__(self)
            Resolver.__init__(self)
else:  # pragma: no cover (PyYAML built without libyaml)
    _Base = yaml.SafeLoader


class _TaskLoader(_Base):  # type: ignore[valid-type,misc]
    """The safe loader with the limits of this module (one instance per file)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._path: list[str] = []
        self._field: dict[int, str] = {}  # id(node) -> dotted field name
        self._values: dict[int, int] = {}  # id(node) -> values it expands to
        self._total = 0  # values so far, counting what aliases repeat

    def _count(self, values: int, line: int) -> None:
        self._total += values
        if self._total > MAX_VALUES:
            raise _Refused("", line, f"holds more than {MAX_VALUES:,} values (counting what "
                           "aliases repeat)")

    def _dotted(self) -> str:
        return "".join(p if p.startswith("[") or i == 0 else f".{p}"
                       for i, p in enumerate(self._path))

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        line = self.peek_event().start_mark.line + 1
        if self.check_event(yaml.AliasEvent):
            node = super().compose_node(parent, index)
            if id(node) not in self._values:
                raise _Refused(self._dotted(), line, "an alias names the collection it is in "
                               "(a structure that contains itself)")
            self._count(self._values[id(node)], line)
            return node
        if parent is not None:
            if len(self._path) >= MAX_DEPTH:
                raise _Refused("", line, f"nests collections deeper than {MAX_DEPTH} levels")
            if isinstance(index, ScalarNode):
                self._path.append(key_text(index.value))
            elif isinstance(index, int):
                self._path.append(f"[{index}]")
            else:  # a key being composed
                self._path.append("(key)")
        node = super().compose_node(parent, index)
        if isinstance(node, MappingNode):  # its field name, for a key given twice
            self._field[id(node)] = self._dotted()
        if parent is not None:
            self._path.pop()
        if isinstance(node, SequenceNode):
            size = 1 + sum(self._values[id(c)] for c in node.value)
        elif isinstance(node, MappingNode):
            size = 1 + sum(self._values[id(k)] + self._values[id(v)] for k, v in node.value)
        else:
            size = 1
        self._count(1, line)
        self._values[id(node)] = size
        return node

    def construct_mapping(self, node: Node, deep: bool = False) -> dict:
        if isinstance(node, MappingNode):
            where = self._field.get(id(node), "")
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                line = key_node.start_mark.line + 1
                if key_node.tag == _MERGE:
                    raise _Refused(where, line, "merge keys (<<) are not supported in task "
                                   "files: write the keys out")
                key = self.construct_object(key_node, deep=deep)
                try:
                    first = seen.get(key)
                except TypeError:  # unhashable: the base class says so
                    break
                if first is not None:
                    field = f"{where}.{key_text(key)}" if where else key_text(key)
                    raise _Refused(field, line, f"is given twice (first at line {first}); "
                                   "YAML would keep only the last: delete one")
                seen[key] = line
        return super().construct_mapping(node, deep=deep)


def read_task_yaml(path: Path) -> Any:
    """The data of the YAML file ``path`` (checked to exist), or an InputError naming it."""
    name = str(path)
    with open(path, "rb") as fh:
        data = fh.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise InputError(name, f"is larger than the {MAX_FILE_BYTES:,}-byte limit of a task "
                         "file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(name, f"is not UTF-8 text (byte {exc.start}): save it as UTF-8"
                         ) from None
    try:
        return yaml.load(text, Loader=_TaskLoader)  # noqa: S506 (a SafeLoader subclass)
    except _Refused as exc:
        where = f"line {exc.line} of {name}"
        if exc.field:
            raise InputError(exc.field, f"{exc.message} ({where})") from None
        raise InputError(name, f"{exc.message} (line {exc.line})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark else ""
        problem = " ".join(str(getattr(exc, "problem", None) or "").split())[:80]
        raise InputError(name, f"is not valid YAML{at}{': ' if problem else ''}{problem}"
                         ) from None
    except (ValueError, OverflowError) as exc:  # a scalar its constructor cannot convert
        raise InputError(name, f"holds a value YAML cannot read: {shown(str(exc))}") from None
    except RecursionError:  # not expected below MAX_DEPTH; never a traceback
        raise InputError(name, f"nests collections deeper than {MAX_DEPTH} levels") from None
