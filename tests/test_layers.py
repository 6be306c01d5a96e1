"""The project's layers, read from the source: imports point down and nothing outside envs/ asks
which scene it holds.

DESIGN.md: `envs` and `vlp_jax` know nothing of `train`, `plan`, `eval`; a `Scene` answers what a
scene name or a channel count would. An import that climbs back up works until the day it makes a
cycle, and a scene test works until the third scene, so both are checked here on every module's
syntax tree (no module is imported). Imports inside functions count like module-level ones: a lazy
import is still a dependency.

An import of `a.b` is an edge to module `a.b` (`a/__init__.py` is module `a`), `from a import b`
to `a.b` where that is a module and to `a` otherwise. Python runs `a/__init__.py` before `a.b`,
but counting that as an edge would make every package that re-exports its own modules a cycle.
"""

from __future__ import annotations

import ast
import functools
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("vlp_jax", "envs", "train", "plan", "eval", "configs")
UPPER = ("train", "plan", "eval")  # what vlp_jax and envs must not import
SCENE_NAMES = frozenset({"aloha", "tabletop", "aloha_kitchen"})
SCENE_CHANNELS = 12  # the kitchen's four views of three channels


def _module_name(path: str) -> str:
    parts = os.path.relpath(path, ROOT)[: -len(".py")].split(os.sep)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@functools.cache
def _sources() -> dict[str, tuple[str, ast.Module]]:
    """Module name -> (path relative to the repository, syntax tree) of every project module."""
    out = {}
    for package in PACKAGES:
        for folder, dirs, names in os.walk(os.path.join(ROOT, package)):
            dirs[:] = sorted(d for d in dirs if not d.startswith((".", "__pycache__")))
            for name in sorted(n for n in names if n.endswith(".py")):
                path = os.path.join(folder, name)
                with open(path, encoding="utf-8") as f:
                    tree = ast.parse(f.read(), filename=path)
                out[_module_name(path)] = (os.path.relpath(path, ROOT), tree)
    return out


def _resolve(name: str) -> str | None:
    """The project module that importing `name` loads last: `name` itself or its longest prefix
    that is a project module; None outside the project."""
    modules = _sources()
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        if ".".join(parts[:end]) in modules:
            return ".".join(parts[:end])
    return None


def _imported(module: str, tree: ast.Module) -> list[tuple[str, int]]:
    """(imported name, line) of every import in `tree`, at any depth, relative imports resolved;
    `from a import b` gives `a.b` where that is a project module and `a` otherwise."""
    package = module if _sources()[module][0].endswith("__init__.py") else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                child = f"{base}.{alias.name}"
                found.append((child if child in _sources() else base, node.lineno))
    return list(dict.fromkeys(found))


@functools.cache
def _imports() -> dict[str, list[tuple[str, str, int]]]:
    """Module -> (imported name, project module it resolves to or "", line) of its imports."""
    return {
        module: [(name, _resolve(name) or "", line) for name, line in _imported(module, tree)]
        for module, (_, tree) in _sources().items()
    }


def _where(module: str, line: int) -> str:
    return f"{_sources()[module][0]}:{line}"


def _upward_imports(layer: str) -> list[str]:
    return [
        f"{_where(module, line)} imports {name}"
        for module, imports in _imports().items()
        if module.split(".")[0] == layer
        for name, _, line in imports
        if name.split(".")[0] in UPPER
    ]


def test_every_package_is_read_with_its_imports():
    modules = _sources()
    for package in PACKAGES:
        assert package in modules, f"{package}/__init__.py is missing"
    edges = {target for imports in _imports().values() for _, target, _ in imports if target}
    # A lazy import inside a function is found: vlp_jax.load imports the bundle on first use.
    assert ("vlp_jax.bundle", "vlp_jax.bundle") in {
        (name, target) for name, target, _ in _imports()["vlp_jax"]
    }
    assert {"vlp_jax.data.schema", "vlp_jax.files", "envs.tabletop.tasks"} <= edges


def test_vlp_jax_imports_nothing_from_train_plan_or_eval():
    offenders = _upward_imports("vlp_jax")
    assert not offenders, "vlp_jax is the bottom layer:\n" + "\n".join(offenders)


def test_vlp_jax_imports_nothing_from_envs():
    offenders = [
        f"{_where(module, line)} imports {name}"
        for module, imports in _imports().items()
        if module.split(".")[0] == "vlp_jax"
        for name, _, line in imports
        if name.split(".")[0] == "envs"
    ]
    assert not offenders, "a model is usable without any simulator:\n" + "\n".join(offenders)


def test_envs_imports_nothing_from_train_plan_or_eval():
    offenders = _upward_imports("envs")
    assert not offenders, "an environment is usable without any model:\n" + "\n".join(offenders)


def _cycles(graph: dict[str, list[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan) of `graph` (module ->
    modules it imports), each sorted."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for target in graph[module]:
            if target not in index:
                visit(target)
                low[module] = min(low[module], low[target])
            elif target in on_stack:
                low[module] = min(low[module], index[target])
        if low[module] == index[module]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == module:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for module in sorted(graph):
        if module not in index:
            visit(module)
    return components


def test_the_cycle_search_finds_a_cycle():
    graph = {"a": ["b"], "b": ["c"], "c": ["a", "d"], "d": [], "e": ["d"]}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({**graph, "c": ["d"]}) == []


def test_no_import_cycle_among_the_project_modules():
    graph = {
        module: sorted({t for _, t, _ in imports if t and t != module})
        for module, imports in _imports().items()
    }
    lines = []
    for component in _cycles(graph):
        members = set(component)
        lines.append("cycle: " + ", ".join(component))
        lines += [
            f"  {_where(module, line)} imports {name}"
            for module in component
            for name, target, line in _imports()[module]
            if target in members and target != module
        ]
    assert not lines, "\n".join(lines)


def _names_a_channel_count(node: ast.expr) -> bool:
    return bool(re.search("channel", ast.unparse(node), re.IGNORECASE))


def _scene_test(node: ast.Compare) -> bool:
    """Whether `node` compares a scene name, or compares 12 with something named after
    channels."""
    operands = [node.left, *node.comparators]
    constants = [
        c.value
        for operand in operands
        for c in ([operand] if isinstance(operand, ast.Constant) else getattr(operand, "elts", []))
        if isinstance(c, ast.Constant)
    ]
    if any(isinstance(v, str) and v in SCENE_NAMES for v in constants):
        return True
    channels = any(
        isinstance(o, ast.Constant) and type(o.value) is int and o.value == SCENE_CHANNELS
        for o in operands
    )
    return channels and any(_names_a_channel_count(o) for o in operands)


def _scene_tests_outside_envs() -> list[str]:
    return [
        f"{_where(module, node.lineno)}: {ast.unparse(node)}"
        for module, (_, tree) in _sources().items()
        if module.split(".")[0] != "envs"
        for node in ast.walk(tree)
        if isinstance(node, ast.Compare) and _scene_test(node)
    ]


def test_the_scene_test_finds_names_and_channel_counts():
    found = [
        _scene_test(ast.parse(code, mode="eval").body)
        for code in (
            'experiment.data.domain != "tabletop"',
            'domain == "aloha"',
            'name in ("aloha_kitchen", "x")',
            "channels == 12",
            "layers.channels(config.model) != 12",
            "12 == image_channels",
        )
    ]
    missed = [
        _scene_test(ast.parse(code, mode="eval").body)
        for code in ('split == "train"', "frames == 12", "channels == 3", 'mode == "aloha2"')
    ]
    assert all(found) and not any(missed), (found, missed)


def test_nothing_outside_envs_compares_a_scene_name_or_a_channel_count():
    offenders = _scene_tests_outside_envs()
    assert not offenders, "a Scene answers instead:\n" + "\n".join(offenders)
