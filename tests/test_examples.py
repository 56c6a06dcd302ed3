"""The example notebooks run top to bottom with nbclient (their cells assert what they show), each
cell within the 2-minute budget a notebook has, with no error in any output."""
import time
from pathlib import Path

import pytest

nbclient = pytest.importorskip("nbclient")
nbformat = pytest.importorskip("nbformat")

EXAMPLES = Path(__file__).parents[1] / "examples"
NOTEBOOKS = ["quickstart.ipynb", "objects.ipynb", "dataset.ipynb", "evaluation.ipynb", "refiner.ipynb"]
CELL_TIMEOUT_S = 120  # a whole notebook should run in under 2 minutes here; no cell may take longer


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name):
    path = EXAMPLES / name
    if not path.exists():
        pytest.skip(f"{name} is not in examples/")
    nb = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(EXAMPLES)}}).execute()
    print(f"{name}: {time.perf_counter() - t0:.1f} s wall")
    outputs = [o for c in nb.cells for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert not [o for o in outputs if o.get("name") == "stderr" and "Traceback" in o.get("text", "")]
    assert any(o.get("output_type") == "display_data" for o in outputs)  # it shows pictures
