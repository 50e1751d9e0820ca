from __future__ import annotations

import pytest

from recipes.benchmark import BenchmarkConfig, main, to_markdown


def test_benchmark_quick_runs_every_row():
    rows = main(BenchmarkConfig(quick=True, repeats=1, threads=1, scaling_max_exponent=4))
    names = " ".join(r[0] for r in rows)
    for expected in ("fit M=10, no EM", "passive-weighted", "exact M-step", "fit + 5 EM",
                     "sklearn", "J* on the 51x51 grid",
                     "fit time vs pairs", "LQR forward", "policy step", "arm FK + Jacobian",
                     "arm one DLS step, 1024", "arm policy step"):  # fmt: skip
        assert expected in names, expected
    table = to_markdown(rows)
    assert table.count("\n") == len(rows) + 1


def test_benchmark_only_runs_the_selected_sections():
    rows = main(BenchmarkConfig(quick=True, repeats=1, threads=1, only=("policy",)))
    names = " ".join(r[0] for r in rows)
    assert "policy step, 1 env" in names and "dispatch floor" in names
    assert "fit M=" not in names and "LQR forward" not in names
    with pytest.raises(ValueError, match="only must list sections"):
        BenchmarkConfig(only=("nope",))
