"""Every notebook in ``notebooks/`` is stored without outputs and runs to the end on short cycles.

The kernel is this interpreter (``sys.executable``): a kernel spec pointing at it is installed into a
temporary prefix, so a ``python3`` spec elsewhere on the machine (whose ``argv`` may name another Python)
is never used.  ``OPTIKIT_SHORT=1`` makes each notebook cut its cycles to their first 600 s;
``MPLBACKEND=Agg`` keeps matplotlib off the display.
"""

import json
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
KERNEL = "optikit-test-python"


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """A kernel spec named :data:`KERNEL` whose argv is this interpreter, found through JUPYTER_PATH."""
    root = tmp_path_factory.mktemp("jupyter")
    spec_dir = root / "kernels" / KERNEL
    spec_dir.mkdir(parents=True)
    spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "optikit test kernel", "language": "python"}
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    saved = {k: os.environ.get(k) for k in ("JUPYTER_PATH", "OPTIKIT_SHORT", "MPLBACKEND")}
    os.environ["JUPYTER_PATH"] = str(root) + (os.pathsep + saved["JUPYTER_PATH"] if saved["JUPYTER_PATH"] else "")
    os.environ["OPTIKIT_SHORT"] = "1"
    os.environ["MPLBACKEND"] = "Agg"
    yield KERNEL
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_there_are_notebooks():
    names = {p.name for p in NOTEBOOKS}
    assert {"ch3_motor_map.ipynb", "ch4_inverter.ipynb", "ch5_sensitivity.ipynb", "ch6_architectures.ipynb"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.get("outputs", []) == [], f"{path.name} cell {i} has stored outputs"
            assert cell.get("execution_count") is None, f"{path.name} cell {i} has an execution count"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, kernel_env, tmp_path):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name=kernel_env, timeout=600,
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError, naming the cell, on any error
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
