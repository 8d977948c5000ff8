"""notebooks/explore_anchors.ipynb runs top to bottom on the CPU (nbclient), against a tiny
checkpoint this test trains for 2 steps on a small synthetic RLDS dataset (32 px, which matches
the simulator defaults at image_size=32)."""

import pathlib

import pytest

from posa_jax.data import rlds
from tests.synthetic import make_episodes
from tests.test_policy import load_config

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "explore_anchors.ipynb"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from posa_jax.train import train
    root = tmp_path_factory.mktemp("notebook")
    data = root / "data"
    rlds.write_episodes(make_episodes(4, length=30), str(data), splits={"train": 1.0})
    cfg = load_config("tiny")
    cfg.data.dir = str(data)
    cfg.data.prefetch = 0
    cfg.train.batch_size = 4
    cfg.train.num_steps = 2
    cfg.train.log_every = 1
    cfg.optim.total_steps = 2
    cfg.optim.warmup_steps = 1
    summary = train(cfg, str(root / "run"), progress=False)
    assert summary["finished"]
    return str(root / "run")


@pytest.mark.slow
def test_notebook_executes(checkpoint, monkeypatch):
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
