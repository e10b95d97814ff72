"""The import graph of tailq: no cycle, every module importable on its own; help and config
errors without torch, highway-env, pandas or pyarrow."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import main_in_fresh_interpreter

import tailq
from tailq import helpcache

PACKAGE = Path(tailq.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "__main__.py":  # runs the CLI when imported
            continue
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imports(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """The tailq modules a module imports, at module level or in a function (an import in a
    function still ties the two modules together), outside ``if TYPE_CHECKING:`` blocks."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    typing_only = {
        id(n)
        for block in ast.walk(tree)
        if isinstance(block, ast.If)
        and ast.unparse(block.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
        for n in ast.walk(block)
    }
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1]
                    + ([base] if base else [])
                )
            found |= {base} | {f"{base}.{a.name}" for a in node.names}
    # a module imports its packages' __init__s too: those edges are not cycles of its own
    return {m for m in found if m in modules and m != name and not name.startswith(m + ".")}


def _cycles(graph: dict[str, set[str]]) -> set[tuple[str, ...]]:
    """The strongly connected components with more than one module (Tarjan), each as its
    modules, sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    components = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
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
                components.append(tuple(sorted(component)))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return set(components)


def test_the_import_graph_has_no_cycle():
    modules = _modules()
    graph = {name: _imports(path, name, modules) for name, path in modules.items()}
    assert _cycles(graph) == set(), "import cycles (modules of each)"


def test_the_cycle_finder_finds_a_cycle_through_a_function_level_import(tmp_path):
    # independent of tailq's own graph: a three-module ring, one edge inside a function
    (tmp_path / "a.py").write_text("import tailq.b\n")
    (tmp_path / "b.py").write_text("def f():\n    from tailq import c\n")
    (tmp_path / "c.py").write_text(
        "from typing import TYPE_CHECKING\nimport tailq.a\nif TYPE_CHECKING:\n    import tailq.d\n"
    )
    (tmp_path / "d.py").write_text("import tailq.c\n")
    modules = {f"tailq.{n}": tmp_path / f"{n}.py" for n in "abcd"}
    graph = {name: _imports(path, name, modules) for name, path in modules.items()}
    assert _cycles(graph) == {("tailq.a", "tailq.b", "tailq.c")}


def test_every_module_imports_on_its_own_in_a_fresh_interpreter():
    names = sorted(_modules())
    script = (
        "import importlib, sys\nbad = []\nfor name in sys.argv[1:]:\n"
        "    for m in [m for m in sys.modules if m == 'tailq' or m.startswith('tailq.')]:\n"
        "        del sys.modules[m]\n"
        "    try:\n        importlib.import_module(name)\n"
        "    except Exception as err:\n        bad.append(f'{name}: {err!r}')\n"
        "print('\\n'.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, *names],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(PACKAGE.parent)},
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


HEAVY = ("torch", "highway_env", "matplotlib", "pandas", "pyarrow")  # none needed to compose


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--help"],
        ["train", "model=aqf", "coupling=spline", "--help"],
        ["rollout", "--help"],
        ["evaluate", "--help"],
        ["train", "trainer.epochs=abc"],
        ["train", "model=foo"],
        ["train", "model.hparams.hidden=0"],
        ["rollout", "run=x", "rollout.samples=0"],
    ],
    ids=" ".join,
)
def test_help_and_config_errors_import_no_heavy_package(argv):
    # the help rendered, not read from the cache
    no_cache = {helpcache.ENV: "/dev/null/tailq-cache"}
    code, heavy, _, err = main_in_fresh_interpreter(argv, HEAVY, **no_cache)
    assert code == (0 if "--help" in argv else 2), err
    assert heavy == dict.fromkeys(HEAVY, False)


def test_built_in_formats_and_writers_are_known_light_and_imported_on_first_use():
    script = (
        "import json, sys\n"
        "from tailq.data.formats import FORMATS, Format, get_format\n"
        "from tailq.data.synthetic.writers import BUILTIN_WRITERS, WRITERS, get_writer,"
        " writer_names\n"
        "configs = {n: f.config.__name__ for n, f in FORMATS.items()}\n"
        "names = writer_names()\n"
        "before = 'pandas' in sys.modules or 'pyarrow' in sys.modules\n"
        "read = {n: [type(get_format(n)).__name__, isinstance(FORMATS[n], Format),"
        " get_format(n).config.__name__, get_format(n).name] for n in sorted(FORMATS)}\n"
        "wrote = {n: get_writer(n) is WRITERS[n] for n in BUILTIN_WRITERS}\n"
        "print(json.dumps([configs, names, before, read, wrote, 'pandas' in sys.modules]))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(PACKAGE.parent)},
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    configs, names, before, read, wrote, after = json.loads(out.stdout)
    assert configs == {"highd": "HighDDataConfig", "ngsim": "NgsimDataConfig"}
    assert names == ["highd", "ngsim"] and before is False
    # the reader replaced its entry: a Format with the same schema, under its own name
    assert read == {
        "highd": ["HighD", True, "HighDDataConfig", "highd"],
        "ngsim": ["Ngsim", True, "NgsimDataConfig", "ngsim"],
    }
    assert wrote == {"highd": True, "ngsim": True} and after is True
