"""The repository's structure rules, checked so that they stay true.

* Imports flow one way: the command line (``rasterkit_cli``) imports the packages, never
  the reverse; ``rasterkit`` never imports ``motioncnn_model``; layers never import the
  store; the evaluation modules (metrics, evaluate, submission) never import torch.
  Each rule is checked twice: in the source (every ``import`` statement, including the
  ones inside functions) and in a fresh interpreter (what importing really pulls in).
* No import cycles where one module stands below another (:data:`BELOW`): the record
  readers below ``rasterkit.womd.formats``, ``motioncnn_model.train_loop`` below
  ``motioncnn_model.train``.
* Packaging: every package folder is listed in ``pyproject.toml``.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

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


def imported_names(path: Path, module: str) -> set[str]:
    """Absolute names of every module ``path`` imports anywhere (relative ones resolved)."""
    names = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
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
    """The evaluation modules: metrics (and any metrics_* helpers), evaluate, submission."""
    names = modules("motioncnn_model")
    return sorted(
        n for n in names if n.rpartition(".")[2].startswith(("metrics", "evaluate", "submission"))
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


#: Modules that stand below another, which imports them: they never import it (not
#: even for type hints), so the two make no import cycle. Checked in the source only: a
#: package's ``__init__`` may import every module of it.
BELOW = [
    # (lower modules, upper module, why)
    (
        ("rasterkit.womd.detect", "rasterkit.womd.parse", "rasterkit.womd.scenario"),
        "rasterkit.womd.formats",
        "the record readers stand below the reader of either format",
    ),
    (
        ("motioncnn_model.train_loop",),
        "motioncnn_model.train",
        "the step loop drives a TrainingRun; the trainer (which is one) imports the loop",
    ),
]


@pytest.mark.parametrize(
    ("lower", "upper", "why"), BELOW, ids=["womd-readers-below-formats", "train-loop-below-train"]
)
def test_no_import_cycle(lower: tuple[str, ...], upper: str, why: str) -> None:
    all_modules = {**modules("rasterkit"), **modules("motioncnn_model")}
    assert upper in all_modules
    offending = [name for name in lower if upper in imported_names(all_modules[name], name)]
    assert not offending, f"{why}: {offending} import {upper}"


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


@pytest.mark.parametrize(("who", "forbidden", "why"), RULES, ids=RULE_IDS)
def test_import_rules_in_a_fresh_interpreter(who, forbidden, why) -> None:
    names = [n for n in who() if not n.endswith("__main__")]
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(names), json.dumps(forbidden)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    offending = json.loads(proc.stdout.splitlines()[-1])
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


def test_console_scripts_resolve() -> None:
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    for name, target in scripts.items():
        module, _, attr = target.partition(":")
        proc = subprocess.run(
            [sys.executable, "-c", f"import {module} as m; m.{attr}(['--help'])"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0 and "Usage:" in proc.stdout, (name, proc.stderr[-2000:])
