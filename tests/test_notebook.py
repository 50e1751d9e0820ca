"""The walk-through notebook: saved with outputs, linked from the README, runs from any cwd.

``pytest --nbmake notebooks`` executes it (from the notebook's folder); here its set-up cell
runs from an unrelated working directory, where it must still find the repository.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "01_pendulum.ipynb"


def _cells() -> list[dict]:
    return json.loads(NOTEBOOK.read_text())["cells"]


def test_saved_with_outputs_and_no_errors():
    code = [c for c in _cells() if c["cell_type"] == "code"]
    assert code and all(c["outputs"] for c in code), "every code cell has saved outputs"
    assert not [o for c in code for o in c["outputs"] if o["output_type"] == "error"]
    images = [o for c in code for o in c["outputs"] if "image/png" in o.get("data", {})]
    assert len(images) >= 4


def test_linked_from_the_readme():
    assert "(notebooks/01_pendulum.ipynb)" in (ROOT / "README.md").read_text()


def test_setup_cell_runs_from_any_working_directory(tmp_path):
    setup = "".join(_cells()[1]["source"])
    assert setup.lstrip().startswith("%matplotlib inline")  # before any other matplotlib use
    assert "matplotlib.use(" not in setup
    script = "\n".join(line for line in setup.splitlines() if not line.startswith("%"))
    script += "\nprint(ROOT, recipe.__file__)\n"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    root, recipe_file = proc.stdout.splitlines()[-1].split()
    assert Path(root) == ROOT and Path(recipe_file) == ROOT / "recipes" / "pendulum.py"
