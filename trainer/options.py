"""Command-line options generated from a config dataclass: one ``--flag`` per field, its type from the annotation,
its help from the field's docstring. A leaf module: it imports nothing of the project."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import textwrap
import types
import typing
from functools import cache
from typing import Any


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The string literal under each field of a dataclass (attribute docstrings are not kept at run time)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _base_type(annotation: Any) -> type:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _base_type(args[0])
    return annotation if isinstance(annotation, type) else str


def parser_for(cls: type, prog: str) -> argparse.ArgumentParser:
    """An argparse parser with one option per dataclass field of ``cls``."""
    p = argparse.ArgumentParser(
        prog=prog,
        description=(cls.__doc__ or "").strip(),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        kind = _base_type(hints[f.name])
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None if required else f.default
        help_ = docs.get(f.name, "").replace("%", "%%")  # argparse %-formats help: a docstring's "97%" is text
        if required:
            p.add_argument(flag, type=kind, required=True, help=help_, metavar=kind.__name__.upper())
        elif kind is bool:
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_)
        else:
            p.add_argument(flag, type=kind, default=default, help=help_, metavar=kind.__name__.upper())
    return p


def config_from_args(cls: type, argv: list[str], prog: str) -> Any:
    ns = parser_for(cls, prog).parse_args(argv)
    return cls(**vars(ns))
