"""The package's layers (docs/architecture.md): every module imports only its own layer or those
below it, and no import circle exists, counting imports inside functions too."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "dronecast"

# bottom to top; a module's layer is its first component below dronecast
LAYERS = (
    ("constants", "errors", "outputs", "configs", "boxes", "version", "progress"),
    ("datasets",),
    ("windows", "subsets"),
    ("metrics",),
    ("inputs", "filters"),
    ("residual",),
    ("evaluation",),
    ("diagnostics",),
    ("synth",),
    ("report",),
    ("pipeline",),
    ("deploy",),
    ("cli",),
)


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, modules: set[str]) -> set[str]:
    """The dronecast modules ``path`` imports anywhere in its body (a ``from m import name`` of a
    submodule counts as that submodule)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        out |= {t for t in targets if t in modules and t != name}
    return out


def import_graph() -> dict[str, set[str]]:
    paths = sorted(SRC.rglob("*.py"))
    modules = {module_name(p) for p in paths}
    return {module_name(p): imported_modules(p, modules) for p in paths}


def layer(module: str) -> int:
    parts = module.split(".")
    if len(parts) == 1:
        return len(LAYERS)  # the package itself re-exports from every layer, lazily
    for index, names in enumerate(LAYERS):
        if parts[1] in names:
            return index
    raise AssertionError(f"{module} is in no layer: add it to LAYERS and docs/architecture.md")


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return [f"{m} → {t}" for m, targets in graph.items() for t in sorted(targets) if layer(t) > layer(m)]


def import_circles(graph: dict[str, set[str]]) -> list[str]:
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    circles = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                circles.append(" → ".join(path[path.index(t):] + [t]))
            elif t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    return circles


def test_every_module_imports_only_downward():
    assert upward_imports(import_graph()) == []


def test_no_import_circle():
    assert import_circles(import_graph()) == []


def test_the_checks_see_an_upward_import_and_a_circle(tmp_path, monkeypatch):
    """The checks above on a package made to fail: a filter importing the pipeline inside a
    function, and the pipeline importing it back."""
    pkg = tmp_path / "dronecast"
    for rel, text in {"__init__.py": "", "filters/__init__.py": "", "pipeline/__init__.py": "",
                      "filters/a.py": "def f():\n    from dronecast.pipeline import b\n",
                      "pipeline/b.py": "from dronecast.filters.a import f\n"}.items():
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(text)
    monkeypatch.setattr(__import__(__name__), "SRC", pkg)
    graph = import_graph()
    assert upward_imports(graph) == ["dronecast.filters.a → dronecast.pipeline.b"]
    assert import_circles(graph) == ["dronecast.filters.a → dronecast.pipeline.b → dronecast.filters.a"]


def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _dotted(node: ast.expr) -> str | None:
    """``a.b.c`` for a chain of attributes on a name, else None."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    return ".".join([node.id, *reversed(parts)]) if isinstance(node, ast.Name) else None


def private_names_used(source: str) -> list[str]:
    """``module.name`` for every private (single-underscore) name of a dronecast module, or of a name
    imported from one, that ``source`` imports (``from dronecast.x import _name``) or reads off what it
    imported (``x._name``, ``dronecast.x._name``, ``x.y._name``), in its code and in the Python scripts
    its strings hold (a test's child process). Attributes of instances (``self._x``) are not seen."""
    tree, bound, used = ast.parse(source), {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("dronecast")):
            module = node.module or "."
            for a in node.names:
                if _is_private(a.name):
                    used.append(f"{module}.{a.name}")
                bound[a.asname or a.name] = f"{module}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("dronecast"):
                    bound[a.asname or "dronecast"] = a.name if a.asname else "dronecast"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr) and (base := _dotted(node.value)):
            head, _, rest = base.partition(".")
            if head in bound:
                used.append(".".join([bound[head], *([rest] if rest else []), node.attr]))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and "import dronecast" in node.value:
            try:
                used += private_names_used(node.value)
            except SyntaxError:  # text, not a script
                pass
    return used


def test_no_private_name_is_used_outside_its_module():
    """Neither the package, its tests, its benchmarks nor its tools use a module's private names from
    outside it: what another module or a test needs is a public, documented name."""
    repo = SRC.parents[1]
    outside = ("tests", "benchmarks", "tools", "examples")
    files = [*SRC.rglob("*.py"), *(p for folder in outside for p in (repo / folder).glob("*.py"))]
    assert [f"{p.relative_to(repo)}: {n}" for p in files for n in private_names_used(p.read_text())] == []


def test_the_private_name_check_sees_every_form():
    script = "import dronecast.deploy.online\\nprint(dronecast.deploy.online._in_script)\\n"
    source = ("import dronecast.inputs.cstr as cstr\n"
              "from dronecast import residual\n"
              "from dronecast.residual import fused\n"
              "from dronecast.subsets import _a_helper, window_keys\n"
              "def f(self):\n"
              "    return (fused._kernel, fused.public, window_keys.__doc__, cstr._cut, residual.gate._rule,\n"
              f"            self._own, \"{script}\", \"import dronecast, but prose\")\n")
    assert sorted(private_names_used(source)) == sorted([
        "dronecast.subsets._a_helper", "dronecast.residual.fused._kernel", "dronecast.inputs.cstr._cut",
        "dronecast.residual.gate._rule", "dronecast.deploy.online._in_script"])


def test_the_readme_layout_names_every_module():
    """README's layout block (``src/dronecast/`` then one line per group, ``dir/a.py, b.py   what they
    do``) names every module of the package, and only modules that exist."""
    lines = (SRC.parent.parent / "README.md").read_text().splitlines()
    named = set()
    for line in lines[lines.index("src/dronecast/") + 1:]:
        if not line.startswith("  "):
            break
        if line.startswith("   "):  # a description's second line
            continue
        folder = ""
        for item in line.strip().split("   ")[0].split(","):
            folder_part, _, base = item.strip().rpartition("/")
            folder = folder_part + "/" if folder_part else folder
            named.add(folder + base)
    modules = {str(p.relative_to(SRC)) for p in SRC.rglob("*.py") if p.name != "__init__.py"}
    covered = {m for m in modules if m in named or any(n.endswith("/") and m.startswith(n) for n in named)}
    assert modules - covered == set()
    assert {n for n in named if not n.endswith("/") and not (SRC / n).exists()} == set()


def _is_kernel(node: ast.AST) -> bool:
    return isinstance(node, ast.FunctionDef) and any("njit" in ast.unparse(d) for d in node.decorator_list)


def kernels_calling_other_files(paths: list[Path]) -> list[str]:
    """numba kernels (``@numba.njit``) that call a kernel imported from another module: numba's cache of the
    caller would keep the callee's old code after the callee's file changes (a ``git pull`` into an
    editable install), so a kernel calls only kernels of its own file."""
    trees = {module_name(p): ast.parse(p.read_text()) for p in paths}
    kernels = {m: {n.name for n in t.body if _is_kernel(n)} for m, t in trees.items()}
    found = []
    for m, tree in trees.items():
        imported = {a.asname or a.name: node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
                    for a in node.names if a.name in kernels.get(node.module or "", ())}
        for fn in (n for n in tree.body if _is_kernel(n)):
            called = {x.func.id for x in ast.walk(fn) if isinstance(x, ast.Call) and isinstance(x.func, ast.Name)}
            found += [f"{m}.{fn.name} → {imported[c]}.{c}" for c in sorted(called & set(imported))]
    return found


def test_no_numba_kernel_calls_a_kernel_of_another_file(tmp_path, monkeypatch):
    assert kernels_calling_other_files(sorted(SRC.rglob("*.py"))) == []
    pkg = tmp_path / "dronecast"  # the check sees such a call
    pkg.mkdir()
    (pkg / "a.py").write_text("import numba\n\n@numba.njit(cache=True)\ndef k(x):\n    return x\n")
    (pkg / "b.py").write_text("import numba\nfrom dronecast.a import k\n\n@numba.njit\ndef j(x):\n    return k(x)\n")
    monkeypatch.setattr(sys.modules[__name__], "SRC", pkg)
    assert kernels_calling_other_files([pkg / "a.py", pkg / "b.py"]) == ["dronecast.b.j → dronecast.a.k"]
