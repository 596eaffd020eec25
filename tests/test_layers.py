"""The package's imports go downwards through its layers and never in a circle.

Every import in lmtcfe_jax/**/*.py, at module level or inside a function, is read with
``ast``. Each module has a layer (:data:`LAYERS`, bottom first; a name covers a package
and its submodules unless a submodule is named itself); a module may import its own layer
and those below, never one above, and no chain of imports may lead back to where it
started. The modules :data:`EXPLAIN` is made of (those it imports that are not named in
:data:`LAYERS`, and theirs in turn) share its layer. Any other module must be added to
:data:`LAYERS`.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "lmtcfe_jax"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE
EXPLAIN = "explain"

# Bottom to top. "" is the package itself (lmtcfe_jax/__init__.py, the public names).
LAYERS = [
    ("environments and data", {"compilation", "envs", "views", "tree", "files", "feasibility", "synthetic",
                                "policies"}),
    ("solver pieces", {"problem", "solve", "ordering", "fit", "sampling", "fidelity", "rollout"}),
    ("explain", {EXPLAIN, ""}),
    ("presentation", {"report", "viz"}),
    ("applications", {"apps"}),
    ("commands and training", {"cli", "policies.train"}),
]


def module_files() -> dict[str, Path]:
    """Module name relative to the package ("" for it, "apps.pendulum", ...) -> file."""
    modules = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def imports_of(name: str, path: Path, modules) -> set[str]:
    """The package's modules that ``name`` imports anywhere in its file: for ``from M
    import x`` the submodule M.x where there is one, else M."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]

    def module_of(dotted: str) -> str | None:
        """The longest prefix of the absolute ``dotted`` that is one of the package's modules."""
        if dotted != PACKAGE and not dotted.startswith(PACKAGE + "."):
            return None
        parts = dotted.split(".")[1:]
        while ".".join(parts) not in modules:
            parts.pop()
        return ".".join(parts)

    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(module_of(alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            source = node.module
            if node.level:
                base = [PACKAGE] + (package.split(".") if package else [])
                source = ".".join(base[:len(base) - node.level + 1] + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                found.add(module_of(sub) if module_of(sub) == sub.removeprefix(PACKAGE + ".") else module_of(source))
    found.discard(None)
    found.discard(name)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = module_files()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def named_layer(name: str) -> int | None:
    """The layer of the most specific name in LAYERS that covers ``name``."""
    parts = name.split(".") if name else [""]
    while parts:
        key = ".".join(parts)
        for level, (_, names) in enumerate(LAYERS):
            if key in names:
                return level
        parts.pop()
    return None


def layers(graph) -> dict[str, int]:
    """Every module's layer; explain's unnamed parts get explain's."""
    layer = {name: named_layer(name) for name in graph}
    stack = [EXPLAIN]
    while stack:
        for target in graph[stack.pop()]:
            if layer[target] is None:
                layer[target] = layer[EXPLAIN]
                stack.append(target)
    return layer


def test_every_module_has_a_layer():
    layer = layers(import_graph())
    unknown = sorted(name for name, level in layer.items() if level is None)
    assert not unknown, (f"modules {unknown} have no layer: add them to LAYERS in "
                         f"tests/test_layers.py (or import them from {EXPLAIN})")


def test_no_import_goes_up_a_layer():
    graph = import_graph()
    layer = layers(graph)
    upward = [f"{name} ({LAYERS[layer[name]][0]}) imports {target} ({LAYERS[layer[target]][0]})"
              for name, targets in sorted(graph.items()) for target in sorted(targets)
              if layer[name] is not None and layer[target] is not None and layer[target] > layer[name]]
    assert not upward, "imports up a layer:\n" + "\n".join(upward)


def test_no_import_circle():
    graph = import_graph()
    circles, state = [], {}   # state: 1 on the current path, 2 done

    def visit(name, path):
        state[name] = 1
        for target in sorted(graph[name]):
            if state.get(target) == 1:
                circles.append(" -> ".join(path[path.index(target):] + [target]))
            elif target not in state:
                visit(target, path + [target])
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_the_graph_sees_function_level_and_relative_imports(tmp_path, monkeypatch):
    package = tmp_path / PACKAGE
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "low.py").write_text("")
    (package / "sub" / "__init__.py").write_text("from . import mid\n")
    (package / "sub" / "mid.py").write_text("def f():\n    from ..low import x\n    import lmtcfe_jax.sub\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", package)
    assert import_graph() == {"": set(), "low": set(), "sub": {"sub.mid"}, "sub.mid": {"low", "sub"}}
