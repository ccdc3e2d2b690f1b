"""The repository's structure rules, checked so that they stay true.

* Imports flow one way: the command line (``rasterkit_cli``) imports the packages, never
  the reverse; ``rasterkit`` never imports ``motioncnn_model``; layers never import the
  store; the evaluation modules (metrics, evaluate, submission) never import torch.
  Each rule is checked twice: in the source (every ``import`` statement, including the
  ones inside functions) and in a fresh interpreter (what importing really pulls in).
* The module graph: no import cycle (lazy imports included), no private name imported
  from another module, no module over :data:`MAX_MODULE_LINES` lines; the first two
  also in a fresh interpreter that imports every module and watches each import.
* Packaging: every package folder is listed in ``pyproject.toml``.
"""

from __future__ import annotations

import ast
import functools
import json
import re
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[1]
FOLDERS = {"rasterkit": "rasterkit", "motioncnn_model": "motioncnn_model", "rasterkit_cli": "cli"}


def modules(package: str) -> dict[str, Path]:
    """Every module of ``package`` (dotted name -> file)."""
    root = REPO / FOLDERS[package.split(".")[0]]
    sub = package.split(".")[1:]
    base = root.joinpath(*sub)
    out = {}
    for path in sorted(base.rglob("*.py")):
        rel = path.relative_to(root).with_suffix("").parts
        if rel[-1] == "__init__":
            rel = rel[:-1]
        out[".".join((package.split(".")[0], *rel))] = path
    return out


@functools.cache
def import_nodes(path: Path) -> tuple[ast.Import | ast.ImportFrom, ...]:
    """Every ``import`` statement of ``path``, anywhere in it (parsed once)."""
    tree = ast.parse(path.read_text())
    return tuple(n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)))


def imported_names(path: Path, module: str) -> set[str]:
    """Absolute names of every module ``path`` imports anywhere (relative ones resolved)."""
    names = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in import_nodes(path):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                names.add(".".join([*base, node.module] if node.module else base))
            else:
                names.add(node.module or "")
    return names


def _matches(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def evaluation_modules() -> list[str]:
    """The evaluation modules: metrics (and any metrics_* helpers), evaluate, predictions,
    submission."""
    names = modules("motioncnn_model")
    return sorted(
        n
        for n in names
        if n.rpartition(".")[2].startswith(("metrics", "evaluate", "predictions", "submission"))
    )


RULES = [
    # (who, forbidden, why)
    (lambda: modules("rasterkit"), ("motioncnn_model", "rasterkit_cli"), "rasterkit is the core"),
    (lambda: modules("motioncnn_model"), ("rasterkit_cli",), "the library never imports its CLI"),
    (lambda: modules("rasterkit.layers"), ("rasterkit.store",), "layers draw, they never store"),
    (
        lambda: dict.fromkeys(evaluation_modules()),
        ("torch", "timm"),
        "evaluation runs without torch",
    ),
    (
        lambda: dict.fromkeys(
            ["rasterkit.reading", "rasterkit.shard_index", "rasterkit.shard_samples"]
        ),
        ("rasterkit.convert", "rasterkit.dask_executor", "rasterkit.store.lock"),
        "the shard readers stand beside the conversion: they read records as it does "
        "(rasterkit.reading), never through its orchestration",
    ),
    (
        lambda: modules("motioncnn_model"),
        ("rasterkit.convert", "rasterkit.dask_executor", "rasterkit.store.lock"),
        "the model reads stores and shards, it never runs a conversion",
    ),
]
RULE_IDS = [
    "rasterkit-core",
    "library-not-cli",
    "layers-not-store",
    "evaluation-without-torch",
    "shard-readers-beside-conversion",
    "model-without-conversion",
]


@pytest.mark.parametrize(("who", "forbidden", "why"), RULES, ids=RULE_IDS)
def test_import_rules_in_the_source(who, forbidden, why) -> None:
    all_modules = {**modules("rasterkit"), **modules("motioncnn_model")}
    offending = {}
    for name in who():
        bad = sorted(n for n in imported_names(all_modules[name], name) if _matches(n, forbidden))
        if bad:
            offending[name] = bad
    assert not offending, f"{why}: {offending}"


_PROBE = """
import importlib, json, sys
found = {}
for name in json.loads(sys.argv[1]):
    importlib.import_module(name)
    for m in sorted(sys.modules):
        if any(m == p or m.startswith(p + ".") for p in json.loads(sys.argv[2])):
            found.setdefault(m, name)  # the first module whose import loaded it
print(json.dumps(found))
"""


def _rule_modules(who: Any) -> tuple[str, ...]:
    return tuple(n for n in who() if not n.endswith("__main__"))


@pytest.fixture(scope="module")
def fresh() -> dict[tuple[str, ...], subprocess.CompletedProcess]:
    """Every fresh interpreter these tests need, all started at once and awaited: one
    import probe per distinct module list of :data:`RULES` (what importing them loads of
    every rule's forbidden prefixes), the import watch over every module, and each
    console script's ``--help``."""
    watched = sorted({p for _, forbidden, _ in RULES for p in forbidden})
    commands = {
        ("rule", *names): ["-c", _PROBE, json.dumps(list(names)), json.dumps(watched)]
        for names in {_rule_modules(who) for who, _, _ in RULES}
    }
    every = sorted(n for n in project_modules() if not n.endswith("__main__"))
    commands[("watch",)] = ["-c", _IMPORT_WATCH, json.dumps(every)]
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    for name, target in scripts.items():
        module, _, attr = target.partition(":")
        commands[("script", name)] = ["-c", f"import {module} as m; m.{attr}(['--help'])"]
    procs = {
        key: subprocess.Popen(
            [sys.executable, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        for key, args in commands.items()
    }
    done = {}
    for key, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        done[key] = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    return done


def _last_json(proc: subprocess.CompletedProcess) -> Any:
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.splitlines()[-1])


@pytest.mark.parametrize(("who", "forbidden", "why"), RULES, ids=RULE_IDS)
def test_import_rules_in_a_fresh_interpreter(who, forbidden, why, fresh) -> None:
    loaded = _last_json(fresh[("rule", *_rule_modules(who))])
    offending = {m: by for m, by in loaded.items() if _matches(m, forbidden)}
    assert not offending, f"{why}: loaded (by) {offending}"


def test_the_rules_see_the_modules() -> None:
    # A rule over no modules would pass vacuously.
    assert "rasterkit.layers.roadmap" in modules("rasterkit.layers")
    assert {"motioncnn_model.metrics", "motioncnn_model.evaluate"} <= set(evaluation_modules())
    assert "motioncnn_model.submission" in evaluation_modules()
    assert "rasterkit.store" in modules("rasterkit")


def test_pyproject_lists_every_package() -> None:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    mapped = {name: REPO / folder for name, folder in config.get("package-dir", {}).items()}
    found = set()
    for top, folder in FOLDERS.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder).parts
            found.add(".".join((top, *rel)))
    assert found == listed, f"missing {sorted(found - listed)}, stale {sorted(listed - found)}"
    assert mapped == {"rasterkit_cli": REPO / "cli"}


def test_console_scripts_resolve(fresh) -> None:
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts
    for name in scripts:
        proc = fresh[("script", name)]
        assert proc.returncode == 0 and "Usage:" in proc.stdout, (name, proc.stderr[-2000:])


# ------------------------------------------------------------- module graph and size

#: The longest a module may grow (one concern a module; beyond this it has two).
MAX_MODULE_LINES = 700


def project_modules() -> dict[str, Path]:
    """Every module of the three packages (dotted name -> file)."""
    return {**modules("rasterkit"), **modules("motioncnn_model"), **modules("rasterkit_cli")}


def _imports(path: Path, module: str, known: Mapping[str, Path]) -> list[tuple[str, str]]:
    """(imported module, imported name or '') of every project import in ``path``,
    anywhere in the file; ``from P import m`` of a submodule ``m`` counts as ``P.m``."""
    out = []
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in import_nodes(path):
        if isinstance(node, ast.Import):
            out += [(a.name, "") for a in node.names if a.name in known]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join([*base, node.module] if node.module else base)
            else:
                source = node.module or ""
            for alias in node.names:
                if f"{source}.{alias.name}" in known:
                    out.append((f"{source}.{alias.name}", ""))
                elif source in known:
                    out.append((source, alias.name))
    return out


def import_cycles(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_import_cycles_are_found() -> None:
    # The detector itself, on a graph with one cycle of three and a self-contained tail.
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set()}
    assert import_cycles(graph) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle() -> None:
    """No two modules import each other, directly or round a loop, even lazily (inside a
    function): a lazy import that closes a loop is a cycle waiting for a refactoring."""
    known = project_modules()
    graph = {
        name: {m for m, _ in _imports(path, name, known) if m != name}
        for name, path in known.items()
    }
    assert import_cycles(graph) == []


def test_no_private_name_crosses_a_module_boundary() -> None:
    """A module imports only public names from another (``from m import _x`` means ``_x``
    wants to be public, or to live where it is used), and a private module
    (``_scenario_wire``) only from beside it, in its own package."""
    known = project_modules()
    offending = []
    for name, path in known.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for source, imported in _imports(path, name, known):
            private_name = imported.startswith("_") and not imported.startswith("__")
            parts = source.split(".")
            private_module = any(p.startswith("_") and not p.startswith("__") for p in parts)
            if private_name or (private_module and package != ".".join(parts[:-1])):
                offending.append(f"{name}: {source} {imported}".rstrip())
    assert offending == []


def test_no_module_is_over_the_limit() -> None:
    long = {
        name: n
        for name, path in project_modules().items()
        if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert long == {}, f"over {MAX_MODULE_LINES} lines: {long}"


def readme_layout_files() -> tuple[set[str], list[str]]:
    """The files the README's layout table names (paths relative to the repository; a
    bare name continues the folder of the path before it in its cell, ``*`` globs),
    and the names that match no file."""
    text = (REPO / "README.md").read_text()
    table = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    named: set[str] = set()
    unmatched = []
    for row in (line for line in table.splitlines() if line.startswith("| ")):
        folder = None
        for token in re.findall(r"`([^`]+)`", row.split("|")[2]):
            if "://" in token or not token.endswith((".py", "/")):
                continue
            if "/" in token:
                folder = token if token.endswith("/") else token.rpartition("/")[0] + "/"
                if token.endswith("/"):
                    continue
                path = token
            else:
                path = f"{folder}{token}"
            hits = {str(p.relative_to(REPO)) for p in REPO.glob(path)}
            named |= hits
            if not hits:
                unmatched.append(path)
    return named, unmatched


def test_the_readme_layout_table_matches_the_files() -> None:
    named, unmatched = readme_layout_files()
    assert unmatched == [], "the README's layout table names files that do not exist"
    every = {
        str(p.relative_to(REPO))
        for folder in FOLDERS.values()
        for p in (REPO / folder).rglob("*.py")
        if p.name not in ("__init__.py", "__main__.py")
    }
    assert sorted(every - named) == [], "modules the README's layout table does not name"


_IMPORT_WATCH = """
import builtins, importlib, importlib.util, json, sys
PROJECT = ("rasterkit", "motioncnn_model", "rasterkit_cli")
cycles, private = set(), set()
real_import = builtins.__import__


def ours(name):
    return name.split(".")[0] in PROJECT


def initializing(name):
    spec = getattr(sys.modules.get(name), "__spec__", None)
    return bool(getattr(spec, "_initializing", False))


def is_submodule(package, item):
    if not hasattr(sys.modules.get(package), "__path__"):
        return False
    return importlib.util.find_spec(f"{package}.{item}") is not None


def watch(name, globals=None, locals=None, fromlist=(), level=0):
    importer = (globals or {}).get("__name__", "")
    target = name
    if level:
        target = importlib.util.resolve_name("." * level + name, globals.get("__package__"))
    if ours(importer) and ours(target):
        # importing a module that is still being executed, other than a package from
        # inside itself, closes a loop
        if initializing(target) and not importer.startswith(target + "."):
            cycles.add((importer, target))
        for item in fromlist or ():
            if item.startswith("_") and not item.startswith("__"):
                if not is_submodule(target, item):
                    private.add(f"{importer}: from {target} import {item}")
    return real_import(name, globals, locals, fromlist, level)


builtins.__import__ = watch
for name in json.loads(sys.argv[1]):
    importlib.import_module(name)
print(json.dumps({"cycles": sorted(map(list, cycles)), "private": sorted(private)}))
"""


def test_no_cycle_or_private_import_in_a_fresh_interpreter(fresh) -> None:
    """What importing every module really does, in a fresh interpreter: no module
    imports one that is still being executed (a cycle), none imports a private name."""
    assert _last_json(fresh[("watch",)]) == {"cycles": [], "private": []}
