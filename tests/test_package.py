from __future__ import annotations

import subprocess
import sys

import torch_eioc


def test_import_is_light():
    code = (
        "import sys, torch_eioc; "
        "heavy = [m for m in ('lerobot', 'pytorch_kinematics', 'matplotlib') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_all_names_exist():
    for name in torch_eioc.__all__:
        assert hasattr(torch_eioc, name), name


def test_quickstart_recipe_runs():
    from recipes.quickstart import QuickstartConfig, main

    result = main(QuickstartConfig(n_per_mode=6, state_trees=2, em_iters=1))
    assert result["ari"] == 1.0
    assert result["n_components"] >= 4
    assert all(abs(v) < 1e6 for v in result.values())
