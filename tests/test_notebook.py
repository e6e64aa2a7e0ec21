"""The walkthrough notebook runs end to end (plan, roll out, collect, train, evaluate,
plot) at its tiny size, in a fresh kernel of this environment."""

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = Path(__file__).resolve().parents[1] / "experiments" / "walkthrough.ipynb"


def test_walkthrough_notebook_runs_at_tiny_size(tmp_path, monkeypatch):
    monkeypatch.setenv("SENSORLOCO_NOTEBOOK_SIZE", "tiny")
    monkeypatch.setenv("SENSORLOCO_NOTEBOOK_WORK", str(tmp_path / "work"))
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "3")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError with the cell's traceback on failure
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    assert "ADMM:" in text and "start points" in text
    assert "kept_rollouts" in text and "test loss" in text and "pd/estimator" in text
    assert (tmp_path / "work" / "data" / "manifest.json").exists()
    assert os.path.isdir(tmp_path / "work" / "nets" / "policy_pd")
