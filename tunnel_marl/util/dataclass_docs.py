"""The docstrings written under the fields of a dataclass, read from its source (they serve
as the help of the command-line flags built from a config dataclass)."""

from __future__ import annotations

import ast
import inspect
import textwrap

__all__ = ["field_docs"]

def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass and of its bases (read from their source).

    A field redefined in a subclass takes the subclass's docstring.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object:
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for stmt, nxt in zip(body[:-1], body[1:], strict=True):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs
