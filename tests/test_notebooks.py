"""The notebooks run top to bottom in a real IPython kernel (the one of the Python running the tests).

Each notebook asserts its own results in its last cells, so a notebook that runs but computes
something wrong fails here too. They must not read /work/shared (users' clones lack it).
"""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
EXPECTED = ("perception_walkthrough.ipynb", "dataset_evaluation.ipynb", "swing_phases.ipynb")
#: Seconds a single cell may take; each notebook is meant to run in well under a minute.
CELL_TIMEOUT_S = 120


def _execute(path: Path):
    from jupyter_client.kernelspec import NATIVE_KERNEL_NAME
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    # The native kernel spec ("python3") runs ``python -m ipykernel_launcher``; jupyter_client
    # resolves that "python" to sys.executable, i.e. this venv's interpreter.
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name=NATIVE_KERNEL_NAME,
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    return nb


def test_expected_notebooks_exist():
    missing = [n for n in EXPECTED if not (NOTEBOOKS / n).is_file()]
    assert not missing, f"notebooks missing from {NOTEBOOKS}: {missing}"


@pytest.mark.parametrize("name", EXPECTED)
def test_notebook_runs_with_a_real_kernel(name):
    path = NOTEBOOKS / name
    text = path.read_text()
    assert "/work/shared" not in text, f"{name} refers to /work/shared"
    nb = _execute(path)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type in ("display_data", "execute_result") and "image/png" in o.get("data", {})]
    assert images, f"{name} produced no figure"
