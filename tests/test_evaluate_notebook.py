"""notebooks/evaluate.ipynb runs top to bottom on the sample workspace and shows the table and the confusion matrix."""

from __future__ import annotations

from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "evaluate.ipynb"


@pytest.mark.slow
def test_evaluate_notebook_runs(sample_workspace_readonly, tmp_path, monkeypatch) -> None:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:  # ipykernel ships the python3 kernelspec into the venv; jupyter_client runs it with this interpreter
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        pytest.fail("no 'python3' Jupyter kernel: run `python -m ipykernel install --sys-prefix`")
    # The notebook builds the sample with the very calls of the test run's sample fixture (write_sample, build_ssv2
    # with videos), or copies $V2C_SAMPLE_WORKSPACE: given the test run's build, it skips a build of its own.
    monkeypatch.setenv("V2C_SAMPLE_WORKSPACE", str(sample_workspace_readonly.root))
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})  # fmt: skip
    client.execute()

    outputs = [out for cell in notebook.cells if cell.cell_type == "code" for out in cell.get("outputs", [])]
    assert not [out for out in outputs if out.output_type == "error"]
    markdown = "".join(out.get("data", {}).get("text/markdown", "") for out in outputs)
    assert "| Run | n | B-1 | B-2 | B-3 | B-4 | R | M | C |" in markdown
    assert "## a) Standard objects" in markdown and "## b) Novel objects (zero-shot)" in markdown
    assert "Relative gain over `full`" in markdown and "no 'command' column" in markdown
    plain = "".join(out.get("data", {}).get("text/plain", "") for out in outputs)
    assert "predicted" in plain and "none" in plain  # the confusion matrix frame
    assert any("image/png" in out.get("data", {}) for out in outputs)  # the confusion matrix figure
    assert "report.json" in plain
