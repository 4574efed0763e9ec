"""The notebooks run top to bottom (executed with nbclient on a fresh kernel)."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
# Notebooks of a few minutes each run in the slow CI job (the default suite stays < 10 min).
SLOW = {
    "quickstart.ipynb",  # 1 min; the README test runs the quick-start command itself
    "shapes.ipynb",
    "ensembles.ipynb",
    "calibration.ipynb",
    "rubble_piles.ipynb",
    "brazil_nut.ipynb",
}
PARAMS = [
    pytest.param(p, marks=pytest.mark.slow, id=p.name)
    if p.name in SLOW
    else pytest.param(p, id=p.name)
    for p in NOTEBOOKS
]


@pytest.mark.parametrize("path", PARAMS)
def test_notebook_runs(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
