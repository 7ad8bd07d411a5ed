"""Imports run one way: the core never loads torch, rosbags or matplotlib."""

from __future__ import annotations

import subprocess
import sys

import pytest

CORE = [
    "mapkit",
    "mapkit.errors",
    "mapkit.geometry",
    "mapkit.occupancy.occmap",
    "mapkit.fileio",
    "mapkit.occupancy.steps",
    "mapkit.occupancy.deskew",
    "mapkit.occupancy.denoise",
    "mapkit.occupancy.doors",
    "mapkit.occupancy.clean",
    "mapkit.occupancy.render",
    "mapkit.occupancy.info",
    "mapkit.occupancy.generate",
    "mapkit.workspace",
    "mapkit.cli",
    "mapkit.cli.common",
    "mapkit.threads",
    "mapkit.scans.scanner",
    "mapkit.recordings.bagfile",
    "mapkit.recordings.tftree",
    "mapkit.recordings.laserscans",
    "mapkit.recordings.trajectories",
    "mapkit.recordings.writer",
    "mapkit.scans.sampling",
    "mapkit.scans.effects",
    "mapkit.scans.raycast",
    "mapkit.scans.dataset",
    "mapkit.scans.preview",
    "mapkit.scans.synth",
    "mapkit.localize.interface",
    "mapkit.localize.score",
    "mapkit.localize.decide",
    "mapkit.localize.field",
    "mapkit.localize.refine",
    "mapkit.localize.icp",
    "mapkit.localize.correlative",
    "mapkit.localize.pipeline",
    "mapkit.localize.calibrate",
    "mapkit.localize.setup",
    "mapkit.recordings.simulate",
    "mapkit.occupancy.degrade",
    "mapkit.warmup",
    "mapkit.formats",
    "mapkit.progress",
    "mapkit.evaluate.groundtruth",
    "mapkit.evaluate.metrics",
    "mapkit.occupancy.mesh",
    "mapkit.occupancy.logodds",
    "mapkit.recordings.mapping",
    "mapkit.localize.localizability",
    "mapkit.localize.run",
    "mapkit.recordings.window",
    "mapkit.scans.incidence",
    "mapkit.scans.profile",
    "mapkit.localize.fitsensor",
    "mapkit.localize.profile_png",
    "mapkit.cli.fit_sensor",
    "mapkit.scans.scanids",
    "mapkit.localize.label",
    "mapkit.cli.label",
    "mapkit.cli",
]
HEAVY = ("torch", "rosbags", "matplotlib", "open3d")


@pytest.mark.parametrize("module", CORE)
def test_core_module_imports_no_heavy_packages(module: str) -> None:
    code = (
        f"import sys, {module}\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"{module} imports {out.stdout.strip()}"


def test_training_imports_no_rosbags_or_matplotlib() -> None:
    code = (
        "import sys, mapkit.train.loop, mapkit.train.infer, mapkit.train.export, mapkit.evaluate.report\n"
        "import mapkit.evaluate.figures\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in ('rosbags', 'matplotlib'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"training or report modules import {out.stdout.strip()} at module level"


def test_command_line_help_stays_light() -> None:
    code = (
        "import sys\nfrom mapkit.cli import build_parser\nbuild_parser()\n"
        f"print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
