"""docs/tutorial.ipynb: its cells are docs/make_tutorial.py's, it carries its outputs, and it runs clean."""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("make_tutorial", ROOT / "docs" / "make_tutorial.py")
make_tutorial = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_tutorial)


def test_the_committed_notebook_is_the_generators_and_reads_without_running():
    import nbformat

    assert make_tutorial.cells_of(make_tutorial.NOTEBOOK) == make_tutorial.CELLS, \
        "stale notebook: run python docs/make_tutorial.py"
    nb = nbformat.read(make_tutorial.NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.outputs for c in code[1:]), "a code cell without its outputs (committed unexecuted?)"
    images = sum("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    assert images >= 3  # the learning curve, the compare plot, the frames
    assert not [o for c in code for o in c.outputs if o.output_type == "error" or o.get("name") == "stderr"]


@pytest.mark.slow
def test_the_notebook_runs_clean_from_a_fresh_folder(tmp_path):
    nb = make_tutorial.build()
    t0 = time.perf_counter()
    seconds = make_tutorial.execute(nb, cwd=tmp_path)  # a cell past CELL_SECONDS raises
    wall = time.perf_counter() - t0
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert len(seconds) == len(code) and max(seconds) < make_tutorial.CELL_SECONDS
    assert not [o for c in code for o in c.outputs if o.output_type == "error" or o.get("name") == "stderr"]
    assert (tmp_path / "logs" / "tutorial" / "ring4_hetero.rrd").stat().st_size > 0
    print(f"tutorial: {len(code)} code cells in {wall:.0f} s, slowest {max(seconds):.1f} s")
