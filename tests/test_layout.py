"""The codebase's layout rules, checked on the source (no imports of the checked code).

* every module opens with a docstring whose first line says what it is;
* no module in the three packages exceeds ``MAX_LINES`` (data and source files aside);
* no import cycle between the project's modules (imports anywhere in a module count, lazy
  ones inside functions included; ``if TYPE_CHECKING:`` blocks do not);
* the layers: ``diffenv`` imports neither ``fitting`` nor the CLI, ``fitting`` not the CLI;
* no private name (leading underscore) is imported from another module, and no private
  attribute of another project module or of optimistix is reached through a module name.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("diffenv", "fitting", "diffenv_cli")
MAX_LINES = 450


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(module: str, level: int, target: str | None) -> str:
    """Absolute dotted name of ``from <level dots><target> import ...`` written in ``module``."""
    if level == 0:
        return target or ""
    base = module.split(".")
    if not _is_package(module):
        base = base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def _project(name: str) -> str | None:
    """The longest project module that ``name`` (a dotted import target) refers to, if any."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in MODULES:
            return cand
        parts.pop()
    return None


def _type_checking_nodes(tree) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                skip.update(id(n) for n in ast.walk(sub))
    return skip


def _imports(module: str):
    """``(target_module, imported_names, lineno)`` for every import in ``module``."""
    tree = ast.parse(MODULES[module].read_text())
    skip = _type_checking_nodes(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node.level, node.module)
            names = [a.name for a in node.names]
            # `from pkg import submodule` imports the submodule itself.
            subs = [n for n in names if f"{target}.{n}" in MODULES]
            rest = [n for n in names if n not in subs]
            for n in subs:
                yield f"{target}.{n}", [], node.lineno
            if rest or not subs:
                yield target, rest, node.lineno


def _edges() -> dict[str, set[str]]:
    graph = {m: set() for m in MODULES}
    for m in MODULES:
        for target, _, _ in _imports(m):
            dst = _project(target)
            if dst is not None and dst != m:
                graph[m].add(dst)
    return graph


def test_every_module_opens_with_a_one_line_summary():
    bad = []
    for name, path in MODULES.items():
        doc = ast.get_docstring(ast.parse(path.read_text()))
        if not doc or not doc.splitlines()[0].strip():
            bad.append(name)
    assert not bad, f"modules without an opening docstring line: {bad}"


def test_no_module_is_oversized():
    sizes = {name: len(path.read_text().splitlines()) for name, path in MODULES.items()}
    big = {n: s for n, s in sizes.items() if s > MAX_LINES}
    print("largest modules:", sorted(sizes.items(), key=lambda kv: -kv[1])[:5])
    assert not big, f"modules over {MAX_LINES} lines: {big}"


def test_no_import_cycles():
    graph = _edges()
    # Parent packages are imported by Python before a submodule; an edge module -> its own parent
    # package's __init__ is therefore a cycle only if __init__ imports the module back, which the
    # search below finds like any other cycle.
    colour, stack, cycles = {}, [], []

    def visit(m):
        colour[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if colour.get(n) == 1:
                cycles.append(stack[stack.index(n) :] + [n])
            elif n not in colour:
                visit(n)
        stack.pop()
        colour[m] = 2

    for m in sorted(graph):
        if m not in colour:
            visit(m)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize(
    "pkg,forbidden",
    [("diffenv", ("fitting", "diffenv_cli")), ("fitting", ("diffenv_cli",))],
)
def test_layers(pkg, forbidden):
    bad = [
        (m, target, line) for m in MODULES if m.split(".")[0] == pkg for target, _, line in _imports(m) if target.split(".")[0] in forbidden
    ]
    assert not bad, f"{pkg} must not import {forbidden}: {bad}"


def test_no_private_names_across_modules():
    bad = []
    for m in MODULES:
        for target, names, line in _imports(m):
            dst = _project(target)
            external_private = target.split(".")[0] == "optimistix" and any(p.startswith("_") for p in target.split("."))
            if external_private:
                bad.append(f"{m}:{line} imports {target}")
            if dst is None or dst == m:
                continue
            if any(p.startswith("_") and p != "__init__" for p in dst.split(".")):
                bad.append(f"{m}:{line} imports the private module {dst}")
            bad += [f"{m}:{line} imports {dst}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
        # Attribute access such as `diffenv._x` or `optimistix._misc` through a module name.
        tree = ast.parse(MODULES[m].read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                base = ast.unparse(node.value)
                if base in ("diffenv", "fitting", "diffenv_cli", "optimistix", "optx") or base.startswith(("diffenv.", "fitting.")):
                    bad.append(f"{m}:{node.lineno} uses {base}.{node.attr}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)
