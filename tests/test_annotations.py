"""Every public function and method of `emtmpc`, `dp_offline` and `hil` is annotated.

Public: the name does not start with `_` (`__init__` counts as public: its parameters must be
annotated, its return may be omitted), and the function is not nested inside another function
(a method of a class defined at module level, or in another such class, is walked). Every
parameter except a method's `self`/`cls`, `*args` and `**kwargs` included, and the return must
carry an annotation. ruff's ANN rules cannot state this: ANN001 flags the parameters of private
functions too, so the rule is written here with `ast`.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("emtmpc", "dp_offline", "hil")

EXCLUDED: set[str] = set()     # every module of the three packages is checked

# Functions known to lack annotations (none): an entry here that is annotated fails the test.
PENDING: set[str] = set()

_Func = ast.FunctionDef | ast.AsyncFunctionDef


def _public_functions(body: list[ast.stmt], in_class: bool) -> Iterator[tuple[_Func, bool]]:
    """(function, is_method) for the public functions of a module or class body, recursing into
    classes but never into a function's body."""
    for node in body:
        if isinstance(node, ast.ClassDef):
            yield from _public_functions(node.body, in_class=True)
        elif isinstance(node, _Func) and (node.name == "__init__" or not node.name.startswith("_")):
            yield node, in_class


def _is_static(func: _Func) -> bool:
    return any(isinstance(d, ast.Name) and d.id == "staticmethod" for d in func.decorator_list)


def _missing(func: _Func, is_method: bool) -> list[str]:
    """The names of func's unannotated parameters, and 'return' if its return is unannotated."""
    a = func.args
    positional = [*a.posonlyargs, *a.args]
    if is_method and not _is_static(func) and positional and positional[0].arg in ("self", "cls"):
        positional = positional[1:]
    params = [*positional, *a.kwonlyargs]
    missing = [p.arg for p in params if p.annotation is None]
    if a.vararg is not None and a.vararg.annotation is None:
        missing.append("*" + a.vararg.arg)
    if a.kwarg is not None and a.kwarg.annotation is None:
        missing.append("**" + a.kwarg.arg)
    if func.returns is None and func.name != "__init__":
        missing.append("return")
    return missing


def unannotated(root: Path = ROOT) -> list[str]:
    """'file:line:function: missing a, b, return' for every public function that lacks one."""
    out = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            if rel in EXCLUDED:
                continue
            tree = ast.parse(path.read_text(), filename=rel)
            for func, is_method in _public_functions(tree.body, in_class=False):
                missing = _missing(func, is_method)
                if missing:
                    out.append(f"{rel}:{func.lineno}:{func.name}: missing {', '.join(missing)}")
    return out


def _file_function(line: str) -> str:
    path, _, func, _ = line.split(":", 3)
    return f"{path}:{func}"


def test_every_public_function_is_annotated():
    found = unannotated()
    bad = [line for line in found if _file_function(line) not in PENDING]
    assert not bad, f"{len(bad)} public functions lack annotations:\n" + "\n".join(bad)
    stale = PENDING - {_file_function(line) for line in found}
    assert not stale, f"annotated now, remove from PENDING: {sorted(stale)}"


def test_the_check_finds_what_it_should(tmp_path):
    """The walker itself: a file with one case of each kind, against the list written by hand."""
    pkg = tmp_path / "emtmpc"
    pkg.mkdir()
    for other in PACKAGES[1:]:
        (tmp_path / other).mkdir()
    (pkg / "m.py").write_text(
        "def ok(a: int, *b: int, c: int = 1, **d: int) -> None: ...\n"
        "def no_return(a: int): ...\n"
        "def no_param(a, b: int) -> int: ...\n"
        "def stars(*b, **d) -> None: ...\n"
        "def _private(a): ...\n"
        "class C:\n"
        "    def __init__(self, x): ...\n"
        "    def __repr__(self): ...\n"
        "    def meth(self, y) -> None: ...\n"
        "    @classmethod\n"
        "    def make(cls) -> 'C': ...\n"
        "    @staticmethod\n"
        "    def st(self) -> None: ...\n"
        "    class Inner:\n"
        "        def deep(self): ...\n"
        "def outer() -> None:\n"
        "    def nested(a): ...\n"
        "    class Local:\n"
        "        def hidden(self, z): ...\n"
    )
    assert unannotated(tmp_path) == [
        "emtmpc/m.py:2:no_return: missing return",
        "emtmpc/m.py:3:no_param: missing a",
        "emtmpc/m.py:4:stars: missing *b, **d",
        "emtmpc/m.py:7:__init__: missing x",
        "emtmpc/m.py:9:meth: missing y",
        "emtmpc/m.py:13:st: missing self",
        "emtmpc/m.py:15:deep: missing return",
    ]
