"""The notebooks run: each is executed top to bottom in a fresh kernel (nbclient), in a temporary
working directory so the files it writes land there, must raise nothing and must draw at least one
figure. The committed files carry no outputs and no execution counts, and each starts from the
embedded synthetic data with a ``DATA = None`` cell that switches it to recorded scenes."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
#: seconds any one cell may take (the slowest fits a model set in well under a minute on 2 cores)
CELL_TIMEOUT = 300


def _ids(paths: list[Path]) -> list[str]:
    return [p.name for p in paths]


def test_there_are_notebooks():
    assert NOTEBOOKS, f"no notebooks under {REPO / 'notebooks'}"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_runs_and_draws(path, tmp_path, monkeypatch):
    # the kernel inherits this environment: no forced backend, so ipykernel's inline backend applies
    monkeypatch.delenv("MPLBACKEND", raising=False)
    # it also inherits conftest.py's compile settings: XLA's expensive passes skipped, and the run's
    # compilation cache (notebook 02's Table 1 run fits the same models on the same tracks as
    # notebook 01 and loads what 01 compiled)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb, kernel_name="python3", timeout=CELL_TIMEOUT, resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError, naming the cell, on the first error
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    images = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.outputs
        if o.output_type in ("display_data", "execute_result") and "image/png" in o.get("data", {})
    ]
    assert images, f"{path.name} drew no figure (no image/png output)"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_committed_notebook_has_no_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for index, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{path.name} cell {index} holds outputs: strip them before committing"
            assert cell.execution_count is None, f"{path.name} cell {index} has an execution count"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_defaults_to_synthetic_data_with_a_switch(path):
    nb = nbformat.read(path, as_version=4)
    assert nb.cells and nb.cells[0].cell_type == "markdown", f"{path.name} does not open with a markdown intro"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and any(line.startswith("DATA = None") for line in code[0].source.splitlines()), (
        f"{path.name}: the first code cell must set DATA = None (a path there switches to real scenes)"
    )
