"""notebooks/demo.ipynb executes headless (nbclient, the python3 kernel of this interpreter)."""

import re
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[2] / "notebooks" / "demo.ipynb"


def test_demo_notebook_runs_and_prints_the_dgc_scale(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    # random weights and a freshly rendered tiny frame: fast, and independent of what is on disk
    monkeypatch.setenv("DNET_JAX_DEMO_WEIGHTS", "random")
    monkeypatch.setenv("DNET_JAX_DATA", str(tmp_path / "no_dataset_here"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError on any failing cell
    text = "".join(
        o.get("text", "")
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.get("output_type") == "stream"
    )
    assert "weights: RANDOM" in text
    m = re.search(
        r"DGC scale f_t = (\d+\.\d+) \| ground ratio = (\d+\.\d+)% \| valid = (True|False)", text
    )
    assert m, text
    assert float(m.group(1)) > 0 and 0 <= float(m.group(2)) <= 100
    images = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if "image/png" in o.get("data", {})
    ]
    assert images, "the qualitative figure was not displayed"
