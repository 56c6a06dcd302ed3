"""The example notebooks run top to bottom with nbclient (their cells assert what they show), each
cell within the 2-minute budget a notebook has, with no error in any output; and what each shows
tells the truth (the checks below read the executed notebooks' outputs)."""
import json
import re
import time
from pathlib import Path

import pytest

nbclient = pytest.importorskip("nbclient")
nbformat = pytest.importorskip("nbformat")

ROOT = Path(__file__).parents[1]
EXAMPLES = ROOT / "examples"
NOTEBOOKS = ["quickstart.ipynb", "objects.ipynb", "dataset.ipynb", "evaluation.ipynb", "refiner.ipynb"]
CELL_TIMEOUT_S = 120  # a whole notebook should run in under 2 minutes here; no cell may take longer


def texts(nb) -> list[str]:
    """Every text a reader sees: the cells' sources and their text and markdown outputs."""
    out = [c.source for c in nb.cells]
    for c in nb.cells:
        for o in c.get("outputs", []):
            out.append(o.get("text", ""))
            out += [o.get("data", {}).get(k, "") for k in ("text/plain", "text/markdown")]
    return out


def markdown_outputs(nb) -> list[str]:
    return [o["data"]["text/markdown"] for c in nb.cells for o in c.get("outputs", [])
            if "text/markdown" in o.get("data", {})]


def table_rows(md: str) -> list[list[str]]:
    """The body rows of a markdown table, as lists of cells."""
    lines = [line for line in md.splitlines() if line.startswith("|")]
    return [[x.strip() for x in line.strip("|").split("|")] for line in lines[2:]]


def check_dataset(nb) -> None:
    """It shows the shipped dataset v1's statistics, not the tests' 9-grasp fixture."""
    counts = json.loads((ROOT / "datasets" / "multigraspset_v1" / "manifest.json").read_text())["counts"]
    shown = "\n".join(texts(nb))
    assert f"multigraspset_v1 | {counts['grasps']} grasps | {counts['conversations']} conversations" in shown
    assert "synth_dataset" not in shown


def check_evaluation(nb) -> None:
    """Scored on the test split, which retrieval's index was not built from: its CD is not 0 (the
    sign of scoring an index on its own examples), and the numbers are said in words."""
    source = "\n".join(c.source for c in nb.cells)
    assert '"--split", "test"' in source and 'split="train"' in source
    table = next(md for md in markdown_outputs(nb) if md.startswith("| Method |"))
    header = [x.strip() for x in table.splitlines()[0].strip("|").split("|")]
    rows = {r[0]: r for r in table_rows(table.split("\n\n")[0])}
    cds = [float(rows["retrieval"][i]) for i, h in enumerate(header) if h.endswith(" CD")]
    assert cds and all(cd > 0.5 for cd in cds), cds
    words = next(md for md in markdown_outputs(nb) if "test-split grasps held" in md)
    assert re.search(r"\*\*retrieval\*\*: \d+ of \d+ test-split grasps held", words)


def check_refiner(nb) -> None:
    """The notebook says in words what the refiner gained or lost, and the words match its table."""
    table = next(md for md in markdown_outputs(nb) if md.startswith("| hand | object |"))
    rows = table_rows(table)
    base, refined = sum(r[2] == "held" for r in rows), sum(r[3] == "held" for r in rows)
    words = next(md for md in markdown_outputs(nb) if md.startswith("On this table the refiner"))
    change = "raised" if refined > base else "lowered" if refined < base else "did not change"
    assert f"**{change}**" in words
    assert f"{base} of {len(rows)} for the base, {refined} of {len(rows)} refined" in words


CHECKS = {"dataset.ipynb": check_dataset, "evaluation.ipynb": check_evaluation, "refiner.ipynb": check_refiner}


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
    assert not any("lift_height" in t for t in texts(nb))  # the legacy lift protocol's field (always 0 now)
    if name in CHECKS:
        CHECKS[name](nb)
