"""Execute the notebooks so they never rot."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


@pytest.mark.parametrize("name", ["explore_splits.ipynb"])
def test_notebook_runs(name, sample_workspace, tmp_path, monkeypatch):
    # The notebook explores $V2C_WORKSPACE, else builds the sample itself with the very calls of the test run's
    # sample fixture (write_sample, build_ssv2 with videos): given a copy of that build, it skips a second one.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("V2C_WORKSPACE", str(sample_workspace.root))
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(notebook, timeout=600, kernel_name="python3").execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "the notebook should show its plots"
