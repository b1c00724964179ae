"""The import graph of our packages has no cycle, counting imports inside functions too, neither
between modules nor between the packages that are the layers (``mjx_vcf.config``, ``.learner``,
``.channels``, ``.program``, ``.host``, ``.vlm``, ``.experiments.*`` and ``envs``); and the code
that runs inside the jitted program never loads the host's (its loop, the VLM providers and
worker pool).

A cycle dodged by moving an import into a function still couples the two modules both ways (and
breaks as soon as someone hoists the import), so the walk reads every ``import`` statement of a
module, at any depth, including ``if TYPE_CHECKING`` blocks.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mjx_vcf", "envs")
LAYERS = (
    "envs",
    "mjx_vcf.config",
    "mjx_vcf.learner",
    "mjx_vcf.channels",
    "mjx_vcf.program",
    "mjx_vcf.host",
    "mjx_vcf.vlm",
    "mjx_vcf.experiments.grid",
    "mjx_vcf.experiments.report",
    "mjx_vcf.experiments.parity",
    "mjx_vcf.experiments.probe",
)
"""The package-level nodes: a module belongs to the longest of these its name starts with (a
module outside all of them, such as ``mjx_vcf.cli``, is a node of its own)."""
DEVICE = ("mjx_vcf.program", "mjx_vcf.channels", "mjx_vcf.learner")
"""The packages whose code runs inside (or builds) the jitted training program."""
HOST_ONLY = ("mjx_vcf.host", "mjx_vcf.vlm.providers", "mjx_vcf.vlm.runtime")
"""What the device packages must never load, directly or through another module."""


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imported(name: str, path: Path, node: ast.Import | ast.ImportFrom, known: set[str]) -> set[str]:
    """Our modules that one import statement loads (``from a import b`` may name a module ``a.b``)."""
    if isinstance(node, ast.Import):
        targets = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        if node.level:
            package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
            package = package[: len(package) - (node.level - 1)]
            base = ".".join([*package, *([node.module] if node.module else [])])
        targets = [base, *(f"{base}.{alias.name}" for alias in node.names)]
    return {t for t in targets if t in known and t != name}


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    known = set(modules)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                edges |= _imported(name, path, node, known)
        graph[name] = edges
    return graph


def _under(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def package_of(module: str) -> str:
    """The package-level node ``module`` belongs to (:data:`LAYERS`)."""
    owners = [p for p in LAYERS if _under(module, (p,))]
    return max(owners, key=len) if owners else module


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """``graph`` with every module replaced by its package-level node (edges inside one dropped)."""
    out: dict[str, set[str]] = {}
    for module, targets in graph.items():
        node = package_of(module)
        out.setdefault(node, set()).update(package_of(t) for t in targets if package_of(t) != node)
    return out


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module that importing ``start`` loads (``start`` excluded)."""
    seen: set[str] = set()
    todo = list(graph[start])
    while todo:
        node = todo.pop()
        if node not in seen:
            seen.add(node)
            todo.extend(graph[node])
    return seen


def host_imports(graph: dict[str, set[str]]) -> list[str]:
    """``device module -> host module`` for every host-only module a device module loads."""
    return [
        f"{module} -> {target}"
        for module in sorted(graph)
        if _under(module, DEVICE)
        for target in sorted(reachable(graph, module))
        if _under(target, HOST_ONLY)
    ]


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as a path ``[a, b, ..., a]``, or None (iterative depth-first search)."""
    colour = dict.fromkeys(graph, 0)  # 0 unvisited, 1 on the stack, 2 done
    for start in sorted(graph):
        if colour[start]:
            continue
        stack = [(start, iter(sorted(graph[start])))]
        colour[start] = 1
        while stack:
            node, children = stack[-1]
            child = next(children, None)
            if child is None:
                colour[node] = 2
                stack.pop()
            elif colour[child] == 1:
                path = [n for n, _ in stack]
                return [*path[path.index(child) :], child]
            elif colour[child] == 0:
                colour[child] = 1
                stack.append((child, iter(sorted(graph[child]))))
    return None


def test_import_graph_is_acyclic():
    graph = import_graph()
    assert len(graph) > 50 and graph["mjx_vcf.cli"], "the walk found our modules and their imports"
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_cycle_finder_sees_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_package_graph_is_acyclic():
    graph = package_graph(import_graph())
    assert set(LAYERS) <= set(graph), "every layer is a node"
    assert "mjx_vcf.host" in graph["mjx_vcf.experiments.grid"], "edges survive the collapse"
    cycle = find_cycle(graph)
    assert cycle is None, "package import cycle: " + " -> ".join(cycle or [])


def test_package_graph_sees_a_cycle_between_packages():
    modules = {
        "mjx_vcf.channels.geometric": {"mjx_vcf.vlm.core.schemas"},
        "mjx_vcf.vlm.core.schemas": set(),
        "mjx_vcf.vlm.providers.local": {"mjx_vcf.channels.geometric"},
    }
    assert find_cycle(modules) is None, "no module-level cycle"
    assert find_cycle(package_graph(modules)) == ["mjx_vcf.channels", "mjx_vcf.vlm", "mjx_vcf.channels"]
    assert package_of("mjx_vcf.experiments.report.table1") == "mjx_vcf.experiments.report"
    assert package_of("mjx_vcf.cli") == "mjx_vcf.cli"


def test_device_code_loads_no_host_code():
    graph = import_graph()
    assert any(_under(m, DEVICE) for m in graph) and any(_under(m, HOST_ONLY) for m in graph)
    offenders = host_imports(graph)
    assert not offenders, "the jitted program loads host code: " + "; ".join(offenders)


def test_host_imports_follows_imports_through_other_modules():
    modules = {
        "mjx_vcf.program.group": {"mjx_vcf.channels.x"},
        "mjx_vcf.channels.x": {"mjx_vcf.vlm.core.y"},
        "mjx_vcf.vlm.core.y": {"mjx_vcf.vlm.runtime.worker"},
        "mjx_vcf.vlm.runtime.worker": set(),
    }
    assert host_imports(modules) == [
        "mjx_vcf.channels.x -> mjx_vcf.vlm.runtime.worker",
        "mjx_vcf.program.group -> mjx_vcf.vlm.runtime.worker",
    ]


def test_importing_the_program_loads_no_host_module():
    """The same at run time (importlib and lazy imports included), in a fresh interpreter."""
    code = (
        "import sys, mjx_vcf.program.program, mjx_vcf.channels.vlm_device; "
        f"print(sorted(m for m in sys.modules if m.startswith({HOST_ONLY!r})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout
