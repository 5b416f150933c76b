"""YAML for config files, read the way a person means it, with bounded work for any input.

PyYAML reads YAML 1.1, whose implicit types surprise: ``1e300`` is a string (1.1 floats need a dot),
``010`` is octal 8, ``1:30`` is 90, ``no`` is False, ``2024-01-01`` a date, and a repeated key silently
replaces the first. Here plain scalars follow the YAML 1.2 core schema (``1e300`` is a float; ``yes``,
``1:30`` and dates stay strings, which the schema then refuses where it wants a number), an integer
with a leading zero is refused as ambiguous, and a repeated key is refused naming it.

Aliases make a small file stand for a huge tree (an "alias bomb": 500 bytes for 10^9 nodes), which
would take the validation minutes and gigabytes. The composer counts the nodes of the tree as it
will be expanded, alias by alias, while it builds it (linear in the file's size), and refuses the file
once the count passes :data:`MAX_NODES`, or its nesting :data:`MAX_DEPTH`.
"""

from __future__ import annotations

import re
from typing import Any

import yaml
from yaml.constructor import ConstructorError
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

MAX_NODES = 1_000_000  # expanded; a 50 000-waypoint path is 150 001
MAX_DEPTH = 64

_INT = "tag:yaml.org,2002:int"
_FLOAT = "tag:yaml.org,2002:float"
_BOOL = "tag:yaml.org,2002:bool"
_NULL = "tag:yaml.org,2002:null"
_AMBIGUOUS = "tag:mamba-hil,2026:leading-zero-int"


try:  # libyaml's parser where PyYAML was built with it (4x faster on a long path); the rest stays Python
    from yaml._yaml import CParser as _Parser

    def _init_parser(loader: Any, stream: str) -> None:
        _Parser.__init__(loader, stream)
except ImportError:  # pragma: no cover - PyYAML without libyaml
    # the pure-Python parser under the C one's name: only one of the two definitions runs
    class _Parser(yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser):  # type: ignore[no-redef]
        pass

    def _init_parser(loader: Any, stream: str) -> None:
        yaml.reader.Reader.__init__(loader, stream)
        yaml.scanner.Scanner.__init__(loader)
        yaml.parser.Parser.__init__(loader)


class BoundedLoader(yaml.composer.Composer, _Parser, yaml.constructor.SafeConstructor, yaml.resolver.Resolver):
    """A safe loader with the YAML 1.2 core schema's plain scalars, duplicate keys refused and the
    expanded size and depth of the document bounded while it is composed (the Python composer,
    before the parser in the MRO, drives the parser's events)."""

    yaml_implicit_resolvers: dict[Any, Any] = {}

    def __init__(self, stream: str) -> None:
        _init_parser(self, stream)
        yaml.composer.Composer.__init__(self)
        yaml.constructor.SafeConstructor.__init__(self)
        yaml.resolver.Resolver.__init__(self)
        self._weights: dict[int, int] = {}  # id(node) -> nodes in its expanded subtree
        self._depth = 0

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        self._depth += 1
        if self._depth > MAX_DEPTH:
            event: Any = self.peek_event()  # the node's first event (libyaml's or PyYAML's)
            raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_DEPTH} levels", event.start_mark)
        node = super().compose_node(parent, index)  # always a node (an alias gives its anchor's)
        self._depth -= 1
        if id(node) not in self._weights:  # a new node (an alias returns the anchored one, already weighed)
            if isinstance(node, ScalarNode):
                weight = 1
            elif isinstance(node, SequenceNode):
                weight = 1 + sum(self._weights[id(item)] for item in node.value)
            else:
                weight = 1 + sum(self._weights[id(k)] + self._weights[id(v)] for k, v in node.value)
            if weight > MAX_NODES:
                raise yaml.composer.ComposerError(
                    None, None, f"expands to more than {MAX_NODES} nodes (aliases included): not a config file",
                    node.start_mark)
            self._weights[id(node)] = weight
        return node

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, MappingNode):
            seen: set[Any] = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    repeated = key in seen
                except TypeError:  # an unhashable key: the constructor names it below
                    continue
                if repeated:
                    raise ConstructorError("while reading a mapping", node.start_mark,
                                           f"duplicate key {key!r}", key_node.start_mark)
                seen.add(key)
        return super().construct_mapping(node, deep=deep)


# loader: a BoundedLoader (typed Any: PyYAML's stubs bind constructors to its own loader classes only)
def _refuse_leading_zero(loader: Any, node: ScalarNode) -> None:
    raise ConstructorError(None, None, f"{node.value!r}: a number with a leading zero is ambiguous (octal in "
                           f"YAML 1.1): write it without the zero, or 0o{node.value.lstrip('+-0')} for octal",
                           node.start_mark)


def _construct_int(loader: Any, node: ScalarNode) -> int:
    value: str = loader.construct_scalar(node)
    if value.startswith(("0o", "0x")):
        return int(value, 0)
    return int(value)


BoundedLoader.add_constructor(_AMBIGUOUS, _refuse_leading_zero)
BoundedLoader.add_constructor(_INT, _construct_int)
# The YAML 1.2 core schema (https://yaml.org/spec/1.2.2/#1032-tag-resolution), in the order it is tried.
for _tag, _pattern, _first in (
    ("tag:yaml.org,2002:merge", r"<<", ["<"]),  # YAML 1.1's merge key, which people use in 1.2 files too
    (_NULL, r"null|Null|NULL|~|", ["n", "N", "~", ""]),
    (_BOOL, r"true|True|TRUE|false|False|FALSE", list("tTfF")),
    (_AMBIGUOUS, r"[-+]?0[0-9]+", list("-+0")),
    (_INT, r"[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+", list("-+0123456789")),
    (_FLOAT, r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?|[-+]?\.(inf|Inf|INF)|\.nan|\.NaN|\.NAN",
     list("-+.0123456789")),
):
    BoundedLoader.add_implicit_resolver(_tag, re.compile(rf"^(?:{_pattern})$"), _first)


def load(text: str) -> Any:
    """The document in ``text``; yaml.YAMLError (with a mark) for anything refused."""
    return BoundedLoader(text).get_single_data()
