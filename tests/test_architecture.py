"""The import contract of pyproject.toml ([tool.importlinter]): imports point down, no cycles.

Every module of the package must sit in a layer (the contract is exhaustive),
so a new module has to be placed before this passes; docs/api.md ("Layers")
says what each layer holds.
"""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


def test_imports_point_down_the_layers():
    pytest.importorskip("importlinter")
    exe = shutil.which("lint-imports") or str(Path(sys.executable).parent / "lint-imports")
    out = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert " 0 broken" in out.stdout and "kept" in out.stdout, out.stdout[-3000:]


def test_benchmarks_import_no_private_module():
    """The benchmarks reach the engine through jaxdem and jaxdem.internal only."""
    import re

    # anything but ``jaxdem`` itself and ``jaxdem.internal``
    private = re.compile(
        r"^\s*(from|import) jaxdem\.(?!internal\b)\w|^\s*from jaxdem import _", re.M
    )
    for path in sorted((ROOT / "benchmarks").glob("*.py")):
        hits = [m.group(0).strip() for m in private.finditer(path.read_text())]
        assert not hits, f"{path.name} imports private modules: {hits}; use jaxdem.internal"


def test_internal_is_not_imported_by_the_package():
    """jaxdem.internal sits on top: import jaxdem leaves it out, and no module uses it."""
    code = "import jaxdem, sys; jaxdem.Simulation; print('jaxdem.internal' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr
    for path in (ROOT / "jaxdem").rglob("*.py"):
        if path.name != "internal.py":
            assert "internal import" not in path.read_text(), path
