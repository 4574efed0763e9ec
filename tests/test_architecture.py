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
    assert "1 kept, 0 broken" in out.stdout, out.stdout[-3000:]
