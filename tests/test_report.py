"""The evaluation report directory: files exist and parse, trajectories round-trip, atomic writes."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mapkit.errors import OutputExistsError, UsageError
from mapkit.evaluate import report as rep
from mapkit.evaluate.metrics import (
    CalibrationFigures,
    LocalizerDecisions,
    NoLocalizedScansError,
    ScanResults,
    summarize,
)
from mapkit.evaluate.report import (
    CSV_COLUMNS,
    PICTURES,
    ReportSources,
    format_summary,
    write_report,
)
from mapkit.formats import stamp_ns_to_tum, tum_text
from mapkit.geometry import Pose2D, wrap_angle
from mapkit.occupancy.occmap import OccupancyMap, save_map
from mapkit.scans.scanner import ScannerModel
from tests.conftest import box_map

N = 40
T0_NS = 1_700_000_000_123_456_789
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: The pictures of a localizer that does not decide (the network); one that does adds the rest.
DECIDED_ONLY = ("precision_coverage.png", "covariance.png", "worst_hypotheses.png")
NET_PICTURES = tuple(f for f, _, _ in PICTURES if f not in DECIDED_ONLY)


def make_results(*, heading_mode: str = "model", n: int = N) -> ScanResults:
    """A loop through a 4 x 3 m room, estimates off by known amounts, two kinds of skipped scans."""
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    gt = np.column_stack([2.0 + 1.2 * np.cos(t), 1.5 + 0.8 * np.sin(t), wrap_angle(t + np.pi / 2)])
    est = gt + np.column_stack([rng.normal(0, 0.05, (n, 2)), rng.normal(0, 0.02, n)])
    est[::9, :2] += 0.7
    reasons = [""] * n
    for i in (5, 6):
        reasons[i] = "no ground truth within 0.05 s"
        gt[i] = est[i] = np.nan
    reasons[20] = "too few returns"
    est[20] = np.nan
    if heading_mode == "gt":
        est[:, 2] = np.nan
    stamps = T0_NS + np.arange(n, dtype=np.int64) * 99_999_999  # ns that a float would round
    lat = np.full(n, 0.002)
    lat[[5, 6, 20]] = np.nan
    return ScanResults(stamps, gt, est, reasons, heading_mode=heading_mode, latency_s=lat)


SCANNER = ScannerModel.from_increment("ring36", -math.pi, 2 * math.pi / 36, 36, 0.1, 5.0)
CAL = CalibrationFigures(400, 0.97, 0.93, 0.996, True, 0.995, 0.62, 0.04, "calibrated now")


def make_decided_results() -> tuple[ScanResults, np.ndarray]:
    """:func:`make_results` as a deciding localizer reports it: scores, runner-up, covariance,
    flags; scan 30 has ground truth but no pose (too few returns). Also ``(N, 36)`` ranges."""
    base = make_results()
    n = base.n_scans
    rng = np.random.default_rng(1)
    est = base.est_poses.copy()
    est[30] = np.nan
    score = np.clip(0.95 - 0.5 * np.nan_to_num(base.error_m, nan=0.0) + rng.normal(0, 0.01, n), 0, 1)
    score[[5, 6, 20, 30]] = np.nan
    runner = base.gt_poses + np.array([1.5, -0.5, 0.3])
    cov = np.tile(np.diag([1e-4, 1e-4, 3e-5]), (n, 1, 1))
    reasons = [""] * n
    reasons[30] = "too few returns (7 < 20)"
    ran = np.array([r == "" for r in base.skip_reasons])
    posed = ran & (np.arange(n) != 30)
    dec = LocalizerDecisions(
        score=score,
        runner_up_poses=np.where(posed[:, None], runner, np.nan),
        runner_up_score=np.where(posed, score - 0.2, np.nan),
        covariance=np.where(posed[:, None, None], cov, np.nan),
        confident=ran & (np.nan_to_num(score) > 0.9),
        ambiguous=np.isin(np.arange(n), [3, 4]),
        reasons=reasons,
        calibration=CAL,
    )
    results = ScanResults(
        base.stamps_ns,
        base.gt_poses,
        est,
        base.skip_reasons,
        heading_mode="model",
        latency_s=base.latency_s,
        decisions=dec,
    )
    ranges = np.full((n, 36), 1.2)
    ranges[:, ::5] = np.inf  # no return
    return results, ranges


@pytest.fixture(scope="module")
def room() -> OccupancyMap:
    return box_map(width_px=44, height_px=34, resolution_m=0.1, origin=Pose2D(-0.2, -0.2, 0.0))


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory, room: OccupancyMap) -> tuple[Path, ScanResults]:
    base = tmp_path_factory.mktemp("report")
    map_yaml = base / "room.yaml"
    save_map(room, map_yaml)
    bag = base / "run_bag"  # a ROS 2 bag is a directory
    bag.mkdir()
    (bag / "metadata.yaml").write_text("x: 1\n")
    (bag / "run_0.mcap").write_bytes(b"\x89MCAP0\r\n")
    model = base / "model.pt"
    model.write_bytes(b"not really a model")
    results = make_results()
    out = base / "report"
    r = write_report(
        out,
        results,
        room,
        sources=ReportSources(model_path=model, map_path=map_yaml, bag_path=bag),
        options={"max_dt_s": 0.05, "heading": "model", "map": map_yaml},
    )
    assert r.out_dir == out
    return out, results


def test_all_files_exist(written: tuple[Path, ScanResults]) -> None:
    out, _ = written
    names = {p.name for p in out.iterdir()}
    expected = {"summary.json", "errors.csv", "trajectory_est.tum", "trajectory_gt.tum", "index.html"}
    expected |= set(NET_PICTURES)
    assert names == expected
    for f in NET_PICTURES:
        assert (out / f).read_bytes()[:8] == PNG_MAGIC
    assert not list(out.parent.glob(".*partial"))
    assert out.stat().st_mode & 0o755 == 0o755  # readable by others, not mkdtemp's 0o700


def test_summary_json(written: tuple[Path, ScanResults]) -> None:
    out, results = written
    doc = json.loads((out / "summary.json").read_text())
    for key in (
        "tool",
        "inputs",
        "options",
        "scans",
        "position_error_m",
        "heading_error_deg",
        "success_rate",
    ):
        assert key in doc
    assert doc["tool"]["version"]
    assert doc["scans"] == {
        "read": N,
        "evaluated": N - 3,
        "localized": N - 3,
        "not_localized": 0,
        "not_localized_reasons": {},
        "skipped": 3,
        "skipped_reasons": {"no ground truth within 0.05 s": 2, "too few returns": 1},
    }
    assert doc["confidence"] is None  # the network decides nothing
    assert set(doc["mean_error_vector_cm"]) == {"x", "y", "scans", "within_m"}
    assert set(doc["position_error_m"]) == {"mean", "median", "rmse", "p90", "p99", "max"}
    assert doc["position_error_m"]["max"] == pytest.approx(float(np.nanmax(results.error_m)))
    assert set(doc["heading_error_deg"]) == {"mean", "median", "rmse", "p90", "p99", "max"}
    assert set(doc["success_rate"]) == {
        "within_0.1_m",
        "within_0.25_m",
        "within_0.5_m",
        "within_1_m",
        "within_5_deg",
        "within_0.25_m_and_5_deg",
    }
    assert doc["latency"]["median_ms"] == pytest.approx(2.0)
    assert doc["latency"]["scans_per_s"] == pytest.approx(500.0)
    for what in ("model", "map", "bag"):
        info = doc["inputs"][what]
        assert re.fullmatch(r"[0-9a-f]{64}", info["sha256"]), what
        assert Path(info["path"]).exists()
    assert doc["inputs"]["bag"]["kind"] == "directory"
    assert re.fullmatch(r"[0-9a-f]{64}", doc["inputs"]["map"]["image_sha256"])
    assert doc["options"]["max_dt_s"] == 0.05
    assert doc["options"]["map"].endswith("room.yaml")  # a Path is written as a string


def test_errors_csv_has_one_row_per_scan_read(written: tuple[Path, ScanResults]) -> None:
    out, results = written
    with open(out / "errors.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == results.n_scans
    assert [int(r["stamp_ns"]) for r in rows] == results.stamps_ns.tolist()
    skipped = {i: r for i, r in enumerate(rows) if r["skip_reason"]}
    assert set(skipped) == {5, 6, 20}
    assert skipped[5]["skip_reason"] == "no ground truth within 0.05 s"
    for r in skipped.values():
        assert r["est_x_m"] == r["error_m"] == r["heading_error_deg"] == ""
    assert skipped[20]["gt_x_m"] != ""  # it had ground truth, just no estimate
    ok = [r for r in rows if not r["skip_reason"]]
    err = np.array([float(r["error_m"]) for r in ok])
    np.testing.assert_allclose(err, results.error_m[results.localized], atol=1e-6)
    gt = np.array([[float(r["gt_x_m"]), float(r["gt_y_m"])] for r in ok])
    est = np.array([[float(r["est_x_m"]), float(r["est_y_m"])] for r in ok])
    np.testing.assert_allclose(np.hypot(*(est - gt).T), err, atol=1e-5)


def read_tum(path: Path) -> tuple[list[int], np.ndarray]:
    """Stamps (exact integer ns from the text) and (K, 3) poses; checks the TUM shape evo wants."""
    stamps, poses = [], []
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            continue
        fields = line.split(" ")
        assert len(fields) == 8, line  # single spaces, no trailing delimiter
        sec, frac = fields[0].split(".")
        assert len(frac) == 9
        stamps.append(int(sec) * 1_000_000_000 + int(frac))
        x, y, z, qx, qy, qz, qw = map(float, fields[1:])
        assert z == qx == qy == 0.0
        assert qz * qz + qw * qw == pytest.approx(1.0)
        poses.append([x, y, 2.0 * math.atan2(qz, qw)])
    return stamps, np.array(poses)


def test_tum_trajectories_round_trip_the_poses(written: tuple[Path, ScanResults]) -> None:
    out, results = written
    loc = results.localized
    stamps, est = read_tum(out / "trajectory_est.tum")
    assert stamps == results.stamps_ns[loc].tolist()
    np.testing.assert_allclose(est[:, :2], results.est_poses[loc, :2], atol=1e-8)
    np.testing.assert_allclose(wrap_angle(est[:, 2] - results.est_poses[loc, 2]), 0.0, atol=1e-9)
    has_gt = np.isfinite(results.gt_poses[:, 0])
    stamps, gt = read_tum(out / "trajectory_gt.tum")
    assert stamps == results.stamps_ns[has_gt].tolist()  # ground truth of scan 20 is there too
    np.testing.assert_allclose(gt[:, :2], results.gt_poses[has_gt, :2], atol=1e-8)
    np.testing.assert_allclose(wrap_angle(gt[:, 2] - results.gt_poses[has_gt, 2]), 0.0, atol=1e-9)


def test_index_html_references_each_picture(written: tuple[Path, ScanResults]) -> None:
    out, _ = written
    page = (out / "index.html").read_text()
    assert page.startswith("<!DOCTYPE html>")
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert sorted(srcs) == sorted(NET_PICTURES)
    for s in srcs:
        assert not s.startswith(("/", "http")) and (out / s).is_file()
    for f in ("summary.json", "errors.csv", "trajectory_est.tum", "trajectory_gt.tum"):
        assert f'href="{f}"' in page
    assert "within 0.25 m" in page and "scans read" in page
    assert "<script" not in page and "http" not in page  # self-contained


def test_stamp_text_keeps_every_nanosecond() -> None:
    assert stamp_ns_to_tum(1_700_000_000_123_456_789) == "1700000000.123456789"
    assert stamp_ns_to_tum(5) == "0.000000005"
    assert stamp_ns_to_tum(-1_500_000_000) == "-1.500000000"
    text = tum_text(np.array([T0_NS]), np.array([[1.0, -2.0, math.pi / 2]]))
    assert (
        text.splitlines()[1]
        == "1700000000.123456789 1.000000000 -2.000000000 0 0 0 0.707106781187 0.707106781187"
    )


def test_heading_from_ground_truth(
    tmp_path: Path, room: OccupancyMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name in ("map_trajectory_png", "worst_estimates_png", "error_heatmap_png"):
        monkeypatch.setattr(rep, name, lambda *a, **k: PNG_MAGIC)  # pictures on a map are tested above
    results = make_results(heading_mode="gt")
    r = write_report(tmp_path / "rep", results, room)
    doc = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert doc["heading_mode"] == "gt" and doc["heading_error_deg"] is None
    assert doc["success_rate"]["within_5_deg"] is None
    _, est = read_tum(tmp_path / "rep" / "trajectory_est.tum")
    loc = results.localized
    np.testing.assert_allclose(wrap_angle(est[:, 2] - results.gt_poses[loc, 2]), 0.0, atol=1e-9)
    text = format_summary(r.summary, report_dir=r.out_dir)
    assert "heading: taken from ground truth" in text


def test_format_summary_is_a_few_plain_lines() -> None:
    s = summarize(make_results())
    text = format_summary(s, report_dir=Path("out"))
    lines = text.splitlines()
    assert 4 <= len(lines) <= 8
    assert lines[0].startswith(
        f"scans: {N} read, {N - 3} localized, 3 skipped (no ground truth within 0.05 s: 2"
    )
    assert "position error: mean" in text and "p90" in text and "p99" in text
    assert "% within 0.1 m" in text and "% within 1 m" in text and "% within 5°" in text
    assert "median 2.00 ms" in text and "500 scans/s" in text
    assert lines[-1] == f"report: {Path('out') / 'index.html'}"


# ----------------------------------------------------------------------------- refusing and failing


def stub_pictures(monkeypatch: pytest.MonkeyPatch, *, failing: str | None = None) -> None:
    """Replace the pictures by a stub (fast); ``failing`` raises instead."""

    def boom(*_a: object, **_k: object) -> bytes:
        raise RuntimeError("drawing failed")

    for f, _, _ in PICTURES:
        name = f.replace(".png", "_png")
        monkeypatch.setattr(rep, name, boom if name == failing else (lambda *a, **k: PNG_MAGIC))


def test_existing_directory_is_refused_without_force(
    tmp_path: Path, room: OccupancyMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    stub_pictures(monkeypatch)
    out = tmp_path / "rep"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    with pytest.raises(OutputExistsError, match="already exists"):
        write_report(out, make_results(), room)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    write_report(out, make_results(), room, force=True)
    assert not (out / "keep.txt").exists() and (out / "summary.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_failure_midway_leaves_nothing(
    tmp_path: Path, room: OccupancyMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    stub_pictures(monkeypatch, failing="error_heatmap_png")  # the last picture: most files are written
    out = tmp_path / "rep"
    with pytest.raises(RuntimeError, match="drawing failed"):
        write_report(out, make_results(), room)
    assert list(tmp_path.iterdir()) == []
    # with --force, the old report stays as it was
    out.mkdir()
    (out / "keep.txt").write_text("old")
    with pytest.raises(RuntimeError, match="drawing failed"):
        write_report(out, make_results(), room, force=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_all_skipped_writes_nothing(tmp_path: Path, room: OccupancyMap) -> None:
    nan3 = np.full((3, 3), np.nan)
    r = ScanResults(np.arange(3, dtype=np.int64), nan3, nan3, ["no ground truth within 0.05 s"] * 3)
    with pytest.raises(NoLocalizedScansError, match="all 3 scans"):
        write_report(tmp_path / "rep", r, room)
    assert list(tmp_path.iterdir()) == []


def test_report_directory_must_not_hold_an_input(tmp_path: Path, room: OccupancyMap) -> None:
    out = tmp_path / "rep"
    out.mkdir()
    bag = out / "run.mcap"
    bag.write_bytes(b"x")
    with pytest.raises(UsageError, match="would replace the bag"):
        write_report(out, make_results(), room, sources=ReportSources(bag_path=bag), force=True)
    assert bag.read_bytes() == b"x"


def test_modules_do_not_import_matplotlib() -> None:
    """Nor torch: the figures draw with mapkit.train.plots, which imports torch only to predict."""
    code = (
        "import sys, mapkit.evaluate.metrics, mapkit.evaluate.report, mapkit.evaluate.figures\n"
        "import mapkit.train.plots\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'torch'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_one_scan_with_zero_error_still_draws(tmp_path: Path, room: OccupancyMap) -> None:
    gt = np.array([[1.0, 1.0, 0.5], [np.nan] * 3])
    r = ScanResults(np.array([0, 10], np.int64), gt, gt.copy(), ["", "no ground truth"], heading_mode="model")
    write_report(tmp_path / "rep", r, room)
    for f in NET_PICTURES:
        assert (tmp_path / "rep" / f).read_bytes()[:8] == PNG_MAGIC


# ----------------------------------------------------------------------------- a localizer that decides


@pytest.fixture(scope="module")
def decided(tmp_path_factory: pytest.TempPathFactory, room: OccupancyMap) -> tuple[Path, ScanResults]:
    out = tmp_path_factory.mktemp("decided") / "report"
    results, ranges = make_decided_results()
    write_report(out, results, room, options={"method": "correlative"}, ranges_m=ranges, scanner=SCANNER)
    return out, results


def test_decided_report_has_the_confidence_pictures(decided: tuple[Path, ScanResults]) -> None:
    out, _ = decided
    for f, _, _ in PICTURES:
        assert (out / f).read_bytes()[:8] == PNG_MAGIC, f
    page = (out / "index.html").read_text()
    assert sorted(re.findall(r'<img src="([^"]+)"', page)) == sorted(f for f, _, _ in PICTURES)
    for text in ("Confidence", "confident precision", "ambiguous", "not localized", "mean error vector"):
        assert text in page, text
    assert "within 0.25 m and 5°" in page
    assert "<script" not in page and "http" not in page


def test_decided_summary_json(decided: tuple[Path, ScanResults]) -> None:
    out, results = decided
    doc = json.loads((out / "summary.json").read_text())
    assert doc["scans"]["not_localized"] == 1 and doc["scans"]["evaluated"] == N - 3
    assert doc["scans"]["not_localized_reasons"] == {"too few returns": 1}
    conf = doc["confidence"]
    ev = results.evaluated
    flagged = results.decisions.confident & results.localized  # type: ignore[union-attr]
    assert conf["confident"] == int(flagged.sum())
    assert conf["coverage"] == pytest.approx(flagged.sum() / ev.sum())
    good = flagged & results.pose_success
    assert conf["precision"] == pytest.approx(good.sum() / flagged.sum())
    assert conf["ambiguous"] == 2
    assert conf["calibration"]["coverage"] == 0.93 and conf["calibration"]["n_scans"] == 400
    # the not-localized scan is a miss: the rates are over the N - 3 evaluated scans
    within = (results.error_m[results.localized] <= 0.25).sum()
    assert doc["success_rate"]["within_0.25_m"] == pytest.approx(within / (N - 3))
    assert doc["success_rate"]["within_0.25_m_and_5_deg"] == pytest.approx(
        results.pose_success.sum() / (N - 3)
    )
    assert set(doc["heading_error_deg"]) >= {"mean", "median", "p99"}
    assert doc["mean_error_vector_cm"]["scans"] == int(within)


def test_decided_errors_csv(decided: tuple[Path, ScanResults]) -> None:
    out, results = decided
    with open(out / "errors.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS
    miss = rows[30]
    assert miss["not_localized_reason"] == "too few returns (7 < 20)" and miss["skip_reason"] == ""
    assert miss["est_x_m"] == miss["error_m"] == miss["score"] == miss["cov_xx"] == ""
    assert miss["confident"] == "false"
    assert rows[5]["confident"] == "" and rows[5]["skip_reason"]  # never ran: no flags
    ok = rows[0]
    assert ok["confident"] in ("true", "false") and ok["ambiguous"] == "false"
    assert rows[3]["ambiguous"] == "true"
    assert float(ok["score"]) == pytest.approx(results.decisions.score[0], abs=1e-4)  # type: ignore[union-attr]
    assert float(ok["runner_up_x_m"]) == pytest.approx(results.gt_poses[0, 0] + 1.5, abs=1e-6)
    assert float(ok["cov_xx"]) == pytest.approx(1e-4) and float(ok["cov_xy"]) == 0.0
    assert float(ok["cov_yawyaw"]) == pytest.approx(3e-5)


def test_decided_terminal_summary() -> None:
    results, _ = make_decided_results()
    text = format_summary(summarize(results))
    assert "1 not localized (too few returns: 1)" in text.splitlines()[0]
    assert "success (not localized = miss):" in text and "within 0.25 m and 5°" in text
    assert "confidence: " in text and "calibration: 93.0 % at 99.6 % on 400 synthetic scans" in text
    assert "mean error vector: x " in text


def test_net_report_has_no_confidence_columns_filled(written: tuple[Path, ScanResults]) -> None:
    out, _ = written
    with open(out / "errors.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert all(r["score"] == r["confident"] == r["runner_up_x_m"] == r["cov_xx"] == "" for r in rows)
    assert "Confidence" not in (out / "index.html").read_text()
