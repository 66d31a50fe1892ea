"""The public functions of the numerics carry numpydoc sections, read from the sources (AST,
no imports run).

For every public top-level function (name not starting with ``_``) of each module directly in
workers/ (not workers/runtime/, not ``__init__.py``): the docstring exists, it has a
``Parameters`` section (the heading underlined with dashes) when the function takes
parameters, and a ``Returns`` (or ``Yields``) section when its return annotation is not
``None``.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _modules() -> list[Path]:
    return sorted(p for p in (ROOT / "workers").glob("*.py") if p.name != "__init__.py")


def _section(doc: str, *names: str) -> bool:
    """Whether ``doc`` has a numpydoc section headed by one of ``names`` (underlined)."""
    alternatives = "|".join(names)
    return (
        re.search(rf"^[ \t]*(?:{alternatives})[ \t]*\n[ \t]*-{{3,}}[ \t]*$", doc, re.M) is not None
    )


def _takes_parameters(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    a = fn.args
    return bool(a.posonlyargs or a.args or a.kwonlyargs or a.vararg or a.kwarg)


def _returns_none(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    r = fn.returns
    return r is not None and (
        (isinstance(r, ast.Constant) and r.value in (None, "None"))
        or (isinstance(r, ast.Name) and r.id == "None")
    )


def _violations(source: str, filename: str = "<source>") -> list[str]:
    """One message per public top-level function of ``source`` that breaks the rule."""
    bad = []
    for node in ast.parse(source, filename).body:
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        if node.name.startswith("_"):
            continue
        doc = ast.get_docstring(node)
        if not doc:
            bad.append(f"{node.name}: no docstring")
            continue
        missing = []
        if _takes_parameters(node) and not _section(doc, "Parameters"):
            missing.append("Parameters")
        if not _returns_none(node) and not _section(doc, "Returns", "Yields"):
            missing.append("Returns")
        if missing:
            bad.append(f"{node.name}: no {' or '.join(missing)} section")
    return bad


def test_the_rule_sees_every_module() -> None:
    names = {p.name for p in _modules()}
    assert len(names) >= 15 and {"lti.py", "nugap.py", "gaptable.py"} <= names
    assert not any("runtime" in p.relative_to(ROOT).parts for p in _modules())


def test_the_rule_flags_functions_without_sections() -> None:
    source = '''
def summary_only(G: object, omega: object) -> float:
    """One line and nothing else."""
    return 0.0


def undocumented(x: int) -> int:
    return x


def parameters_only(x: int) -> int:
    """Summary.

    Parameters
    ----------
    x : int
        A number.
    """
    return x


def returns_nothing(x: int) -> None:
    """Summary.

    Parameters
    ----------
    x : int
        A number.
    """


def no_arguments() -> int:
    """Summary.

    Returns
    -------
    int
        One.
    """
    return 1


def _private(x: int) -> int:
    return x
'''
    assert _violations(source) == [
        "summary_only: no Parameters or Returns section",
        "undocumented: no docstring",
        "parameters_only: no Returns section",
    ]
    # a heading without its underline is not a section
    assert _violations(
        'def f(x: int) -> int:\n    """S.\n\n    Parameters: x.\n    Returns: x."""\n'
    )


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_public_functions_have_numpydoc_sections(path: Path) -> None:
    bad = _violations(path.read_text(), str(path))
    assert not bad, f"{path.relative_to(ROOT)}:\n  " + "\n  ".join(bad)
