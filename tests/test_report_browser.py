"""index.html in a real browser: headless Chromium loads the report and every picture shows.

The test page is a copy of index.html with a tiny script appended that, once the page has
loaded, writes into the title whether every ``<img>`` is complete with a non-zero natural
width (a picture that is missing or not a PNG has none); ``--dump-dom`` prints the DOM after
that, and the test reads the title back. Skipped, with the reason, where Debian's
``chromium`` is not installed (``tools/install.sh`` installs it when it can).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from mapkit.evaluate.report import PICTURES, write_report
from mapkit.geometry import Pose2D
from mapkit.occupancy.occmap import OccupancyMap
from tests.conftest import box_map
from tests.test_report import SCANNER, make_decided_results

CHROMIUM = Path("/usr/bin/chromium")
CHECK = (
    "<script>window.addEventListener('load', () => { const imgs = [...document.images]; "
    "document.title = (imgs.every(i => i.complete && i.naturalWidth > 0) ? 'ALL-LOADED' : 'MISSING') "
    "+ ' ' + imgs.length; });</script>"
)


def _chromium_or_skip() -> Path:
    if not (CHROMIUM.is_file() and os.access(CHROMIUM, os.X_OK)):
        pytest.skip(
            f"{CHROMIUM} is not installed (apt-get install chromium; tools/install.sh does it as root)"
        )
    return CHROMIUM


def _title_in_browser(page: Path, profile: Path) -> str:
    """The document title after headless Chromium loaded ``page`` and ran its scripts."""
    cmd = [
        str(_chromium_or_skip()),
        "--headless",
        "--no-sandbox",  # needed as root
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        "--virtual-time-budget=5000",
        "--dump-dom",
        page.as_uri(),
    ]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"chromium could not run here: {err}")
    if out.returncode != 0 and "<html" not in out.stdout:
        pytest.skip(f"chromium could not render here (exit {out.returncode}): {out.stderr.strip()[-300:]}")
    found = re.search(r"<title>([^<]*)</title>", out.stdout)
    assert found, out.stdout[:500]
    return found.group(1)


def _test_copy(report: Path, dest: Path) -> Path:
    """The report copied to ``dest`` with the check script appended to a copy of index.html."""
    shutil.copytree(report, dest)
    page = dest / "check.html"
    text = (dest / "index.html").read_text(encoding="utf-8")
    assert text.count("</body>") == 1
    page.write_text(text.replace("</body>", CHECK + "</body>"), encoding="utf-8")
    return page


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    _chromium_or_skip()
    room: OccupancyMap = box_map(width_px=44, height_px=34, resolution_m=0.1, origin=Pose2D(-0.2, -0.2, 0.0))
    results, ranges = make_decided_results()
    out = tmp_path_factory.mktemp("browser") / "report"
    write_report(out, results, room, ranges_m=ranges, scanner=SCANNER)
    return out


def test_every_picture_loads_in_chromium(report: Path, tmp_path: Path) -> None:
    page = _test_copy(report, tmp_path / "copy")
    assert _title_in_browser(page, tmp_path / "profile") == f"ALL-LOADED {len(PICTURES)}"


def test_a_missing_picture_is_seen(report: Path, tmp_path: Path) -> None:
    """The check itself: a picture that is not there, or not an image, is reported."""
    page = _test_copy(report, tmp_path / "copy")
    (page.parent / "worst_hypotheses.png").unlink()
    (page.parent / "error_cdf.png").write_bytes(b"not a png")
    assert _title_in_browser(page, tmp_path / "profile") == f"MISSING {len(PICTURES)}"
