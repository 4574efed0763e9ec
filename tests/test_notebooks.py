"""The notebooks run top to bottom (executed with nbclient on a fresh kernel).

A notebook whose sizes are set in a cell tagged ``parameters`` runs here with
the small sizes of ``SMALL``, set in a cell inserted after that one (the
convention of papermill), so that the suite checks that every cell runs
without spending the minutes the full sizes take. The notebooks are stored
with the outputs of their full sizes.
"""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
SMALL = {
    "calibration.ipynb": "MAX_ITER, REPOSE_COLUMNS, REPOSE_DRAWS, REPOSE_STEPS = 2, 2, 2, 400\n"
    "SWEEP_VALUES, SWEEP_STEPS = 2, 200",
    "rubble_piles.ipynb": "N_SPHERES, REALIZATIONS = 16, 1",
    "brazil_nut.ipynb": "N_GRAINS, CYCLES = 80, 1",
    "shapes.ipynb": "N_GRAINS, T_MAX = 16, 0.01",
    "ensembles.ipynb": "STEPS = 500",
}
# Notebooks of a minute or more each run in the slow CI job (the default suite stays < 10 min).
SLOW = {"quickstart.ipynb", *SMALL}
PARAMS = [
    pytest.param(p, marks=pytest.mark.slow, id=p.name)
    if p.name in SLOW
    else pytest.param(p, id=p.name)
    for p in NOTEBOOKS
]


def with_small_sizes(nb, overrides: str):
    """``nb`` with a cell of ``overrides`` after its ``parameters`` cell."""
    tagged = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, "the notebook needs exactly one cell tagged 'parameters'"
    nb.cells.insert(tagged[0] + 1, nbformat.v4.new_code_cell(overrides))
    return nb


def test_every_notebook_with_sizes_has_small_ones():
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        if any("parameters" in c.metadata.get("tags", []) for c in nb.cells):
            assert path.name in SMALL, f"{path.name}: add its small sizes to SMALL"


@pytest.mark.parametrize("path", PARAMS)
def test_notebook_runs(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    if path.name in SMALL:
        nb = with_small_sizes(nb, SMALL[path.name])
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
