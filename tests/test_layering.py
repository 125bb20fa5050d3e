"""The library never imports the service (docs: DESIGN.md, Layout): no ``backend`` import anywhere under
``casog/`` — at module level or inside a function — and importing the library's entry modules loads no
``backend`` module (the service's commands reach ``casog`` through an entry point, loaded on first use)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SERVICE = "backend"


def _is_service(module: str) -> bool:
    return module == SERVICE or module.startswith(SERVICE + ".")


def service_imports(source: str, filename: str = "<string>") -> list[str]:
    """``file:line: statement`` for every import of the service in ``source`` (any depth of nesting,
    ``importlib.import_module("backend...")`` and ``__import__("backend...")`` included)."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names if _is_service(a.name)]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module] if node.level == 0 and node.module and _is_service(node.module) else []
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            arg = node.args[0].value
            names = [arg] if name in ("import_module", "__import__") and isinstance(arg, str) and _is_service(arg) else []
        else:
            continue
        if names:
            found.append(f"{filename}:{node.lineno}: {ast.unparse(node)}")
    return found


def test_the_checker_sees_every_form_of_import() -> None:
    src = ("import os\nimport backend\nimport backend.app as a\nfrom backend import cli\n"
           "from backend.services import tokens\nimport backendish\nfrom . import backend\n"
           "def f():\n    from backend.cli import register\n    import importlib\n"
           "    importlib.import_module('backend.cli')\n    __import__('backend')\n")
    assert [ln.split(":")[1] for ln in service_imports(src)] == ["2", "3", "4", "5", "9", "11", "12"]


def test_no_module_of_the_library_imports_the_service() -> None:
    files = sorted((ROOT / "casog").rglob("*.py"))
    assert len(files) > 20  # the walk reaches the library
    found = [hit for p in files for hit in service_imports(p.read_text(), str(p.relative_to(ROOT)))]
    assert found == []


def test_importing_the_library_loads_no_service_module() -> None:
    code = ("import casog.cli, casog.train, casog.sim, casog.evaluate; import sys; "
            "loaded = [m for m in sys.modules if m == 'backend' or m.startswith('backend.')]; "
            "assert not loaded, loaded")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr


def test_the_cli_gets_the_service_commands_from_the_entry_point_group(monkeypatch) -> None:
    from importlib.metadata import EntryPoint

    import casog.cli

    assert {"serve", "worker", "viewer", "upload"} <= set(casog.cli._entry_point_commands())  # pyproject's group
    gone = EntryPoint("gone", "casog_gone_service.cli:register", casog.cli.ENTRY_POINT_GROUP)
    monkeypatch.setattr(casog.cli, "entry_points", lambda group: [gone])
    assert casog.cli._entry_point_commands() == {}  # its package is not installed: no commands, no error


def test_the_run_config_and_the_service_schemas_import_without_torch() -> None:
    """The service validates job requests with the library's config and vocabularies: that must not
    load torch into the API process (seconds and ~300 MB per process)."""
    code = ("import casog.train, casog.train.config, backend.schemas; import sys; "
            "from casog.train import make_config; make_config('casog', 'cpu'); "
            "assert 'torch' not in sys.modules, 'torch loaded'")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
