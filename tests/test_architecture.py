"""The package's architecture, checked on its source: the import graph among ``lmms.*``
modules has no cycle, no module imports another's private (underscore) names, and
dependencies point down the layers:

    spec (scenario, arena, rule, schedule, metrics, result, io, tables, version, checkpoint)
      <- levels (lmms.kernels, lmms.models; never each other)
      <- runner (runner, recorder, resources) <- plots (plots, render) <- studies <- cli
      <- the top-level package ``lmms`` (the facade)

An edge may stay within a layer or point to a lower one. Imports inside functions (lazy
imports) and under ``if TYPE_CHECKING:`` count like any other: a cycle is a cycle. Importing
a submodule (``from lmms.studies import reproduce``) is an edge to that submodule, not to its
package's ``__init__``.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]

#: Layers, lowest first: (name, module prefixes). A module belongs to the first layer with a
#: prefix equal to it or a package prefix of it.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("spec", ("lmms.scenario", "lmms.rule", "lmms.schedule", "lmms.metrics", "lmms.result",
              "lmms.io", "lmms.tables", "lmms.version", "lmms.checkpoint", "lmms.process",
              "lmms.arena")),
    ("levels", ("lmms.kernels", "lmms.models")),
    ("runner", ("lmms.runner", "lmms.recorder", "lmms.resources")),
    ("plots", ("lmms.plots", "lmms.render")),
    ("studies", ("lmms.studies",)),
    ("cli", ("lmms.cli",)),
    ("facade", ("lmms",)),
]
#: Pairs of module prefixes that must not import each other, though in one layer.
SEPARATE: list[tuple[str, str]] = [("lmms.kernels", "lmms.models")]


# -- reading the source ------------------------------------------------------------------------


def package_dirs() -> dict[str, Path]:
    """Package name -> source folder, from pyproject.toml (``packages``, ``package-dir``)."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    st = cfg["tool"]["setuptools"]
    where = st.get("package-dir", {})
    out = {}
    for pkg in st["packages"]:
        if pkg in where:
            out[pkg] = ROOT / where[pkg]
        else:
            parent, _, leaf = pkg.rpartition(".")
            out[pkg] = (ROOT / where[parent] / leaf) if parent in where else ROOT / pkg
    return out


def module_sources() -> dict[str, Path]:
    """Every ``lmms.*`` module name -> its file."""
    mods = {}
    for pkg, folder in package_dirs().items():
        for f in sorted(folder.glob("*.py")):
            mods[pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"] = f
    return mods


def _is_package(name: str, modules: dict[str, Path]) -> bool:
    f = modules.get(name)
    return f is not None and f.name == "__init__.py"


def imports_of(name: str, source: str, modules: dict[str, Path]):
    """``(edges, private)`` of one module: the ``lmms.*`` modules it imports (anywhere in the
    file), and ``(target, name)`` for each underscore name it takes from another module
    (``from lmms.x import _y`` or ``x._y`` on an imported module)."""
    tree = ast.parse(source)
    package = name if _is_package(name, modules) else name.rpartition(".")[0]
    edges: set[str] = set()
    private: set[tuple[str, str]] = set()
    aliases: dict[str, str] = {}  # local name -> lmms module it is bound to

    def known(mod: str) -> str | None:
        while mod and mod not in modules:
            mod = mod.rpartition(".")[0]
        return mod or None

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                target = known(a.name) if a.name.split(".")[0] == "lmms" else None
                if target:
                    edges.add(target)
                    if a.asname:
                        aliases[a.asname] = target
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            if base.split(".")[0] != "lmms":
                continue
            for a in node.names:
                sub = f"{base}.{a.name}"
                if sub in modules:
                    edges.add(sub)
                    aliases[a.asname or a.name] = sub
                    continue
                target = known(base)
                if target is None:
                    continue
                edges.add(target)
                if _private(a.name) and target != name:
                    private.add((target, a.name))
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases and _private(node.attr)
                and aliases[node.value.id] != name):
            private.add((aliases[node.value.id], node.attr))
    edges.discard(name)
    return edges, private


def _private(attr: str) -> bool:
    return attr.startswith("_") and not (attr.startswith("__") and attr.endswith("__"))


def import_graph() -> tuple[dict[str, set[str]], dict[str, set[tuple[str, str]]]]:
    modules = module_sources()
    graph, private = {}, {}
    for name, path in modules.items():
        graph[name], private[name] = imports_of(name, path.read_text(encoding="utf-8"),
                                                modules)
    return graph, private


# -- the checks ----------------------------------------------------------------------------------


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or ``None`` when the graph has none."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return path[path.index(m):] + [m]
            if m not in state and (found := visit(m)):
                return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def _under(mod: str, prefix: str) -> bool:
    return mod == prefix or mod.startswith(prefix + ".")


def layer_of(mod: str) -> int:
    """Index in :data:`LAYERS` of the module's layer (the facade matches ``lmms`` only)."""
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (mod == p) if p == "lmms" else _under(mod, p):
                return i
    raise AssertionError(f"{mod} is in no layer of tests/test_architecture.py: place it")


def layering_violations(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for a in sorted(graph):
        for b in sorted(graph[a]):
            la, lb = layer_of(a), layer_of(b)
            if lb > la:
                out.append(f"{a} ({LAYERS[la][0]}) imports {b} ({LAYERS[lb][0]}), a higher layer")
            for p, q in SEPARATE:
                if (_under(a, p) and _under(b, q)) or (_under(a, q) and _under(b, p)):
                    out.append(f"{a} imports {b}: {p} and {q} must not import each other")
    return out


# -- the tests -------------------------------------------------------------------------------------


def test_the_checks_can_fail() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert layering_violations({"lmms.result": {"lmms.runner"}, "lmms.runner": set()})
    assert layering_violations({"lmms.kernels.world": {"lmms.models.ode"},
                                "lmms.models.ode": set()})
    assert not layering_violations({"lmms.cli.run": {"lmms.runner"}, "lmms.runner": set()})
    mods = {m: Path(m.replace(".", "/") + ".py")
            for m in ("lmms.x", "lmms.y", "lmms.pkg.z")} | {"lmms.pkg": Path("pkg/__init__.py")}
    edges, private = imports_of("lmms.x", "from lmms.y import _p, q\nfrom lmms import pkg\n"
                                "def f():\n    import lmms.pkg.z as z\n    return z._r, pkg._s\n",
                                mods)
    assert edges == {"lmms.y", "lmms.pkg", "lmms.pkg.z"}
    assert private == {("lmms.y", "_p"), ("lmms.pkg.z", "_r"), ("lmms.pkg", "_s")}
    edges, _ = imports_of("lmms.pkg.z", "from . import zz\nfrom ..y import q\n",
                          mods | {"lmms.pkg.zz": Path("pkg/zz.py")})
    assert edges == {"lmms.pkg.zz", "lmms.y"}


def test_every_package_folder_is_listed_in_pyproject() -> None:
    dirs = package_dirs()
    for pkg, folder in dirs.items():
        assert (folder / "__init__.py").is_file(), pkg
        for sub in folder.iterdir():
            if (sub / "__init__.py").is_file():
                assert f"{pkg}.{sub.name}" in dirs, f"{pkg}.{sub.name} missing from pyproject"


def test_the_graph_is_read() -> None:
    graph, _ = import_graph()
    for mod in ("lmms", "lmms.cli", "lmms.studies.reproduce", "lmms.kernels.world",
                "lmms.models.ode", "lmms.io"):
        assert mod in graph
    assert "lmms.runner" in graph["lmms"]
    assert "lmms.kernels.world" in graph["lmms.runner"]  # a lazy import counts


def test_no_import_cycles() -> None:
    graph, _ = import_graph()
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_module_uses_another_modules_private_names() -> None:
    _, private = import_graph()
    bad = [f"{m} uses {t}.{n}" for m, uses in sorted(private.items()) for t, n in sorted(uses)]
    assert not bad, "\n".join(bad)


def test_dependencies_point_down_the_layers() -> None:
    graph, _ = import_graph()
    bad = layering_violations(graph)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("mod", ["lmms.kernels", "lmms.models"])
def test_levels_do_not_import_runner_studies_or_cli(mod) -> None:
    graph, _ = import_graph()
    for a, targets in graph.items():
        if _under(a, mod):
            for b in targets:
                assert not any(_under(b, p) for p in ("lmms.runner", "lmms.studies",
                                                      "lmms.cli", "lmms.plots")), (a, b)
