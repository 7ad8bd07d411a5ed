"""The install compiles the kernels: after ``warm_up`` a new process loads them from the cache."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mapkit.scans.raycast import numba_available
from mapkit.warmup import STAGES, warm_up

pytestmark = pytest.mark.skipif(not numba_available(), reason="numba is not installed")


def test_warm_up_runs_every_stage() -> None:
    seconds = warm_up()
    assert set(seconds) == set(STAGES)
    assert all(s >= 0.0 for s in seconds.values())


def test_a_command_after_warm_up_compiles_nothing(tmp_path: object) -> None:
    """The signatures warm_up compiles are the ones synth uses: a synth run after it only hits the cache."""
    warm_up()
    code = (
        "import numpy as np\n"
        "from mapkit.occupancy.generate import generate_apartment\n"
        "from mapkit.scans.scanner import scanner_preset\n"
        "from mapkit.scans.synth import SynthOptions, synthesize\n"
        "from mapkit.scans import _raycast_numba as k\n"
        "import tempfile, pathlib\n"
        "m = generate_apartment(rooms=2, seed=2, size_m=(6.0, 8.0))\n"
        "out = pathlib.Path(tempfile.mkdtemp()) / 'ds'\n"
        "opts = SynthOptions(n=200, seed=0)\n"
        "synthesize(m, scanner_preset('paper'), out, opts, threads=2, preview_scans=0)\n"
        "synthesize(m, scanner_preset('paper'), out.with_name('ds1'), opts, threads=1, preview_scans=0)\n"
        "st = [k.cast_kernel.stats, k.cast_kernel_serial.stats]\n"
        "print(sum(sum(s.cache_hits.values()) for s in st), sum(sum(s.cache_misses.values()) for s in st))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    hits, misses = (int(x) for x in out.stdout.split())
    assert misses == 0, f"synth compiled {misses} kernel signature(s) that warm_up did not"
    assert hits >= 1
