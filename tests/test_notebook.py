"""notebooks/explore_anchors.ipynb runs top to bottom on the CPU (nbclient), against a tiny
checkpoint trained for 2 steps on a small synthetic RLDS dataset (``tiny_checkpoint`` in
conftest.py)."""

import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "explore_anchors.ipynb"


@pytest.mark.slow
def test_notebook_executes(tiny_checkpoint, monkeypatch):
    checkpoint = tiny_checkpoint
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.setenv("POSA_CHECKPOINT", checkpoint)
    monkeypatch.setenv("POSA_NOTEBOOK_STEPS", "12")  # two policy calls
    nb = nbformat.read(str(NOTEBOOK), as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    text = "".join(o.get("text", "") for cell in nb.cells if cell.cell_type == "code"
                   for o in cell.get("outputs", []))
    assert checkpoint in text
    assert "chunk (1, 30, 17)" in text and "steps 12 | success" in text
    images = [o for cell in nb.cells if cell.cell_type == "code"
              for o in cell.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) == 3  # both cameras with maps, the actions, the last frame with maps
