"""The package's layers: exceptions in one module, the config at the bottom (no import circle)."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import hbrl
import hbrl.errors as errors

PACKAGE = Path(hbrl.__file__).parent
MODULES = sorted(
    "hbrl." + ".".join(p.relative_to(PACKAGE).with_suffix("").parts)
    for p in PACKAGE.rglob("*.py") if p.name != "__init__.py"
)


def _classes(path: Path) -> list[tuple[str, list[str]]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [(node.name, [ast.unparse(b) for b in node.bases])
            for node in ast.walk(tree) if isinstance(node, ast.ClassDef)]


def test_every_exception_class_is_defined_in_errors() -> None:
    exception_bases = {"Exception", "ValueError", "OSError", "RuntimeError", "KeyboardInterrupt"}
    found = {}
    for path in PACKAGE.rglob("*.py"):
        for name, bases in _classes(path):
            if name.endswith(("Error", "Interrupted", "Diverged")) or exception_bases & set(bases):
                found[name] = path.relative_to(PACKAGE).as_posix()
    outside = {name: where for name, where in found.items() if where != "errors.py"}
    assert outside == {}, outside
    for name in errors.__all__:
        if name != "INPUT_ERRORS":
            assert issubclass(getattr(errors, name), BaseException)


@pytest.mark.parametrize(("module", "name"), [
    ("hbrl.config", "ConfigError"), ("hbrl.storage.filecheck", "FileCheckError"),
    ("hbrl.storage.buffer", "BufferFileError"),
    ("hbrl.results.runs", "ReportError"), ("hbrl.results.report", "ReportError"),
    ("hbrl.storage.io", "OutputError"),
    ("hbrl.training.run", "TrainInterrupted"), ("hbrl.training.run", "TrainDiverged"),
    ("hbrl.training.callbacks", "TrainDiverged"), ("hbrl.cli", "Interrupted"),
    ("hbrl.sweeps.pipeline", "SweepInterrupted"),
])
def test_old_names_are_the_errors_modules_classes(module: str, name: str) -> None:
    assert getattr(importlib.import_module(module), name) is getattr(errors, name)


def test_the_buffer_error_no_longer_shadows_the_builtin() -> None:
    assert errors.BufferFileError is not BufferError
    assert issubclass(errors.BufferFileError, errors.FileCheckError)
    assert issubclass(errors.FileCheckError, ValueError)


def _loaded_after_import(module: str) -> set[str]:
    code = (f"import sys, importlib; importlib.import_module({module!r}); "
            "print('\\n'.join(m for m in sys.modules if m == 'hbrl' or m.startswith('hbrl.')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, timeout=300)
    return set(done.stdout.split()) - {module}


def _hbrl_imports(path: Path) -> set[str]:
    """The hbrl modules a file imports anywhere, inside functions too."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module == "hbrl":
            found |= {f"hbrl.{a.name}" for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hbrl"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("hbrl")}
    return found


def test_the_config_and_the_errors_import_nothing_above_them() -> None:
    assert _hbrl_imports(PACKAGE / "errors.py") == set()
    assert _hbrl_imports(PACKAGE / "model" / "grid.py") <= {"hbrl._core"}  # the compiled core only
    below = {"hbrl.errors", "hbrl.model.grid", "hbrl.config_fields", "hbrl.env_config"}
    assert _hbrl_imports(PACKAGE / "config_fields.py") == {"hbrl.errors"}
    assert _hbrl_imports(PACKAGE / "env_config.py") <= below
    assert _hbrl_imports(PACKAGE / "config.py") <= below | {"hbrl.resolve"}
    # the one name above it: hbrl.resolve, inside the config's two delegates (Config.planner,
    # Config.resolved), not when the module loads
    tree = ast.parse((PACKAGE / "config.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hbrl"):
            assert node.module in below, node.module
    lazy = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module == "hbrl"]
    assert all([a.name for a in n.names] == ["resolve"] for n in lazy) and len(lazy) == 2


@pytest.mark.slow
def test_the_config_imports_nothing_above_it() -> None:
    assert _loaded_after_import("hbrl.config") == {"hbrl", "hbrl.errors", "hbrl.model",
                                                   "hbrl.model.grid", "hbrl.config_fields",
                                                   "hbrl.env_config"}
    assert _loaded_after_import("hbrl.errors") == {"hbrl"}
    assert _loaded_after_import("hbrl.model.grid") == {"hbrl", "hbrl.model"}


@pytest.mark.slow
def test_every_module_imports_on_its_own() -> None:
    """Each module imports first in a fresh interpreter (an import circle fails there)."""
    code = ("import importlib, sys\n"
            "for name in sys.argv[1:]:\n"
            "    for m in [m for m in sys.modules if m.startswith('hbrl.') and m != 'hbrl._core']:\n"
            "        del sys.modules[m]\n"
            "    importlib.import_module(name)\n")
    done = subprocess.run([sys.executable, "-c", code, *MODULES], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]


def _load_time_imports(path: Path) -> set[str]:
    """The hbrl modules a file imports when it loads: its top level, not functions or
    ``if TYPE_CHECKING:`` blocks."""
    found: set[str] = set()

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, ast.ImportFrom) and node.module == "hbrl":
                found.update(f"hbrl.{a.name}" for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hbrl"):
                found.add(node.module)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names if a.name.startswith("hbrl"))
            elif isinstance(node, ast.Try):
                visit(node.body)
            elif isinstance(node, ast.If) and "TYPE_CHECKING" not in ast.unparse(node.test):
                visit(node.body)
                visit(node.orelse)

    visit(ast.parse(path.read_text(encoding="utf-8")).body)
    return found


# What each subpackage may import when it loads: the layers below it (docs/architecture.md).
BELOW = {"hbrl.errors", "hbrl.config", "hbrl.config_fields", "hbrl.env_config", "hbrl._core",
         "hbrl.reference", "hbrl.runtime"}
ALLOWED = {
    "model": BELOW | {"hbrl.model", "hbrl.storage.filecheck"},
    "envs": BELOW | {"hbrl.model", "hbrl.envs"},
    "planners": BELOW | {"hbrl.model", "hbrl.envs", "hbrl.planners"},
    "storage": BELOW | {"hbrl.storage", "hbrl.envs.observation", "hbrl.resolve"},
    "training": BELOW | {"hbrl.model", "hbrl.envs", "hbrl.planners", "hbrl.storage",
                         "hbrl.training", "hbrl.methods", "hbrl.resolve"},
}


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_each_layer_imports_only_the_layers_below_it(layer: str) -> None:
    allowed = ALLOWED[layer]
    wrong = {}
    for path in sorted((PACKAGE / layer).glob("*.py")):
        above = {m for m in _load_time_imports(path)
                 if not any(m == a or m.startswith(a + ".") for a in allowed)}
        if above:
            wrong[path.name] = sorted(above)
    assert wrong == {}, wrong


def test_the_spec_names_are_the_layers_objects() -> None:
    """SPEC section 6 and 8 names keep working from the package's face."""
    import hbrl.belief
    import hbrl.envs.pettingzoo
    import hbrl.model.belief
    import hbrl.pettingzoo
    import hbrl.planners
    import hbrl.planners.pathmi

    assert hbrl.belief.LGCPBelief is hbrl.model.belief.LGCPBelief
    assert hbrl.planners.pathmi_scores is hbrl.planners.pathmi.pathmi_scores
    assert hbrl.pettingzoo.parallel_env is hbrl.envs.pettingzoo.parallel_env


def test_no_module_of_the_package_imports_the_spec_faces() -> None:
    """`hbrl.belief` and `hbrl.pettingzoo` are re-exports for users; the package imports the
    modules they re-export (docs/architecture.md)."""
    faces = {"hbrl.belief", "hbrl.pettingzoo"}
    users = {p.relative_to(PACKAGE).as_posix(): sorted(_hbrl_imports(p) & faces)
             for p in PACKAGE.rglob("*.py") if p.name not in ("belief.py", "pettingzoo.py")
             or p.parent != PACKAGE}
    assert {k: v for k, v in users.items() if v} == {}
