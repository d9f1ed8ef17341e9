"""pytest entry for the ``MamiModel.step`` benchmark (prints timings, asserts none).

Excluded by default (pyproject ``addopts = "-m 'not benchmark'"``); run with::

    .venv/bin/python -m pytest -m benchmark -s benchmarks/test_bench_model_step.py
"""

from __future__ import annotations

import math

import pytest
from bench_model_step import main


@pytest.mark.benchmark
def test_bench_model_step(capsys):
    result = main(["--steps", "500", "--repeats", "2"])
    with capsys.disabled():
        print()
        for key, value in result.items():
            print(f"{key}: {value:.1f}")
    # Only that the run produced numbers; timing depends on the machine.
    assert all(math.isfinite(v) and v > 0 for v in result.values())
