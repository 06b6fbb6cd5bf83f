"""Descriptions of config dataclass fields, read from the class's own source, so that a
parameter's default and description exist once (the dataclass) and the ROS nodes declare
their parameters from it (cdp_bridge.nodeutil.declare_config).

A field is described by the string literal right after it (an attribute docstring) or by
an entry of an ``Attributes:`` section in the class docstring.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import textwrap
from functools import lru_cache


@lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """{field name: one-line description} of a dataclass; every field must have one."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs: dict[str, str] = {}
    for node, following in zip(body, body[1:] + [None]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())
    section = re.search(r"^Attributes:\n(.*?)(?:\n\S|\Z)", inspect.cleandoc(cls.__doc__ or ""),
                        re.S | re.M)
    if section:
        for name, text in re.findall(r"^ {4}(\w+): (.*?)(?=^ {4}\w+: |\Z)", section.group(1),
                                     re.S | re.M):
            docs.setdefault(name, " ".join(text.split()))
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in docs]
    if missing:
        raise TypeError(f"{cls.__name__} fields without a description: {', '.join(missing)}")
    return docs
