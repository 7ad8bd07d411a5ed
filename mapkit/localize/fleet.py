"""Many recordings at once: ``mapkit localize A.mcap B.mcap ...`` on this machine or a Dask cluster.

A fleet records many hours; each recording is localized exactly as ``mapkit localize BAG``
does it (:func:`~mapkit.localize.run.localize_recording`), as one task. The tasks run here one
after another (the default: no cluster, no new start-up), or on a Dask cluster
(``distributed``, :func:`connect`): a running scheduler given by address
(``tcp://host:8786``), or ``local:N``, a cluster of ``N`` single-threaded worker processes on
this machine. Each task localizes its recording into a temporary directory on its worker and
sends the files back as bytes, so the workers need the recordings and the map (a shared
file system) but not the output directory. The output is one directory: ``OUT/<recording>/``
holding what ``mapkit localize <recording> -o OUT/<recording>`` writes (byte for byte the same
``poses.csv``), and ``OUT/summary.json`` over all of them; it is built aside and renamed at the
end, so a failed run leaves nothing that looks complete.

Why Dask and not Ray, by measurement (``benchmarks/bench_fleet.py``, 8 simulated recordings,
2026-12-24, 2 cores): the same tasks took 16.3 s on one Dask worker and 9.0 s on two (1.81x),
18.6 and 11.5 s as Ray tasks (1.62x); a local Dask cluster starts in 0.3-0.5 s, Ray in 2.0 s;
every ``poses.csv`` was the same as on this machine on both. The tasks are coarse (a recording
each), independent and return small files: Ray's actors and shared-memory object store bring
nothing to them, and Dask's distributed is a small pure-Python package.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from mapkit.errors import MapkitError, UsageError
from mapkit.localize.run import LocalizeOptions

__all__ = [
    "FleetResult",
    "connect",
    "evaluate_recordings",
    "find_recordings",
    "localize_recordings",
    "one_recording",
]

#: Recording file types found in a directory (and ROS 2 bag directories: with metadata.yaml).
RECORDING_SUFFIXES = (".mcap", ".bag")
#: How long to wait for a cluster's scheduler to answer.
CONNECT_TIMEOUT_S = 5.0


def find_recordings(paths: Sequence[str | Path]) -> list[Path]:
    """The recordings named: files and ROS 2 bag directories as they are; a directory that is not
    a bag stands for the recordings in it (``*.mcap``, ``*.bag`` and bag directories, sorted).
    Refuses a path that does not exist, a folder without recordings, and two recordings of one
    name (their outputs would collide), in one line."""
    out: list[Path] = []
    for raw in paths:
        p = Path(raw).expanduser()
        if not p.exists():
            raise UsageError(f"{p}: no such recording")
        if p.is_dir() and not (p / "metadata.yaml").exists():
            found = sorted(q for q in p.iterdir() if _is_recording(q))
            if not found:
                raise UsageError(f"{p}: a folder with no recordings in it (*.mcap, *.bag, ROS 2 bag folders)")
            out += found
        else:
            out.append(p)
    names: dict[str, Path] = {}
    for p in out:
        n = _name(p)
        if n in names:
            raise UsageError(f"two recordings named {n}: {names[n]} and {p} (their outputs would collide)")
        names[n] = p
    return out


def one_recording(paths: Sequence[Path]) -> bool:
    """Whether a command's recordings are one recording (a file, a ROS 2 bag folder, or a path that
    is not there: its own command says so), not several or a folder of them."""
    if len(paths) != 1:
        return False
    p = paths[0]
    return p.is_file() or (p / "metadata.yaml").exists() or not p.exists()


def _is_recording(q: Path) -> bool:
    return (q.is_file() and q.suffix in RECORDING_SUFFIXES) or (q.is_dir() and (q / "metadata.yaml").exists())


def _name(bag: Path) -> str:
    return bag.name[: -len(bag.suffix)] if bag.suffix in RECORDING_SUFFIXES else bag.name


def connect(address: str) -> Any:
    """A Dask ``distributed.Client`` for ``address``: ``local:N`` starts ``N`` single-threaded
    worker processes here; anything else is a scheduler's address, refused in one line when
    nothing answers there within :data:`CONNECT_TIMEOUT_S`."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - a dependency
        raise MapkitError("--cluster needs Dask's distributed (pip install 'dask[distributed]')") from None
    if address.startswith("local:"):
        try:
            n = int(address.split(":", 1)[1])
        except ValueError:
            n = 0
        if n < 1:
            raise UsageError(f"--cluster {address}: local:N wants a whole number of workers >= 1")
        import dask

        # Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536 in their workers, which stops glibc
        # from raising its trim threshold as large arrays come and go: a recording took 1.45x
        # as long in such a worker (measured, 2026-12-24). The local workers go without it; a
        # cluster of your own: set distributed.nanny.pre-spawn-environ likewise.
        dask.config.set({"distributed.nanny.pre-spawn-environ": {}})
        cluster = LocalCluster(  # type: ignore[no-untyped-call]
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=50
        )
        return Client(cluster)  # type: ignore[no-untyped-call]
    try:
        return Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError, ValueError) as err:
        raise MapkitError(
            f"--cluster {address}: no Dask scheduler answers there ({type(err).__name__}); start one "
            "(dask scheduler) or give local:N"
        ) from None


def _evaluate_one(
    bag: str, map_path: str, model: str | None, options: Any
) -> tuple[str, dict[str, bytes], dict[str, Any]]:
    """One recording evaluated (``evaluate BAG``) in a temporary directory: its name, every file of
    its report (paths relative to it) as bytes, its summary."""
    from mapkit.evaluate.run import evaluate_recording

    with tempfile.TemporaryDirectory(prefix="mapkit-fleet-") as d:
        rep = evaluate_recording(
            bag, model, Path(d) / "rep", map_path=map_path, options=options, progress=False
        )
        root = Path(rep.out_dir)
        files = {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}
    return _name(Path(bag)), files, json.loads(files["summary.json"])  # as the report says it


def _one(bag: str, map_path: str, options: LocalizeOptions) -> tuple[str, dict[str, bytes], dict[str, Any]]:
    """One recording, localized in a temporary directory: its name, its files' bytes, its summary."""
    from mapkit.localize.run import localize_recording

    with tempfile.TemporaryDirectory(prefix="mapkit-fleet-") as d:
        res = localize_recording(bag, map_path, Path(d) / "out", options=options)
        files = {name: (res.out_dir / name).read_bytes() for name in res.files}
    return _name(Path(bag)), files, res.summary


@dataclass(frozen=True)
class FleetResult:
    """What :func:`localize_recordings` wrote: the directory, the recordings, the summary."""

    out_dir: Path
    recordings: tuple[str, ...]
    summary: dict[str, Any]


def localize_recordings(
    bags: Sequence[str | Path],
    map_path: str | Path,
    out_dir: str | Path,
    *,
    options: LocalizeOptions | None = None,
    cluster: str | None = None,
    force: bool = False,
    info: Callable[[str], None] | None = None,
) -> FleetResult:
    """Localize every recording of ``bags`` (:func:`find_recordings`) in ``map_path`` into
    ``out_dir`` (module docstring): here, one after another, or on the Dask ``cluster``
    (:func:`connect`). Each recording uses one thread (``options.threads`` is set to 1: the
    parallelism is over recordings). Everything is checked before the work: the recordings,
    the output, the cluster."""
    from mapkit import __version__

    say = info or (lambda _msg: None)
    found, out = _checked(bags, map_path, out_dir, force)
    opts = replace(options or LocalizeOptions(), threads=1)
    results, seconds = _run(_one, [(str(b), str(map_path), opts) for b in found], cluster, say)
    per = {name: s for name, _f, s in results}
    total = {
        k: sum(int(s.get("counts", {}).get(k, 0)) for s in per.values())
        for k in ("scans", "localized", "confident", "ambiguous")
    }
    summary = {
        "tool": f"mapkit {__version__}", "map": str(map_path), "cluster": cluster or "this machine",
        "recordings": len(results), "seconds": seconds, "totals": total, "per_recording": per,
    }  # fmt: skip
    _write(out, results, lambda _tmp: summary, force)
    return FleetResult(out, tuple(n for n, _f, _s in results), summary)


Task = tuple[str, dict[str, bytes], dict[str, Any]]


def _checked(
    bags: Sequence[str | Path], map_path: str | Path | None, out_dir: str | Path, force: bool
) -> tuple[list[Path], Path]:
    """Before any work: the recordings (:func:`find_recordings`), the output (refused when it
    exists without ``force``), the map (when one is given)."""
    from mapkit.fileio import check_writable

    found = find_recordings(bags)
    out = Path(out_dir).expanduser()
    check_writable(out, force=force)
    if map_path is not None and not Path(map_path).exists():
        raise UsageError(f"{map_path}: no such map")
    return found, out


def _run(
    fn: Callable[..., Task], args: list[tuple[Any, ...]], cluster: str | None, say: Callable[[str], None]
) -> tuple[list[Task], float]:
    """``fn(*a)`` for every ``a`` of ``args``: here in turn, or as tasks on the Dask ``cluster``;
    the results in ``args``' order and the seconds taken."""
    client = None if cluster is None else connect(cluster)
    t0 = time.perf_counter()
    try:
        if client is None:
            say(f"fleet    {len(args)} recordings, one after another on this machine")
            results = []
            for i, a in enumerate(args):
                results.append(fn(*a))
                say(f"fleet    {i + 1} of {len(args)}: {results[-1][0]}")
        else:
            workers = len(client.scheduler_info().get("workers", {}))
            say(f"fleet    {len(args)} recordings on the Dask cluster {cluster} ({workers} workers)")
            results = client.gather([client.submit(fn, *a, pure=False) for a in args])
    finally:
        if client is not None:
            local = getattr(client, "cluster", None)
            client.close()
            if local is not None and cluster is not None and cluster.startswith("local:"):
                local.close()
    return list(results), time.perf_counter() - t0


def _write(
    out: Path, results: list[Task], summary: Callable[[Path], dict[str, Any]], force: bool
) -> dict[str, Any]:
    """``out/<recording>/...`` and ``out/summary.json`` (``summary(tmp)``, made from the files
    written under ``tmp``), built aside and renamed at the end; returns the summary."""
    from mapkit.fileio import atomic_directory

    with atomic_directory(out, force=force) as tmp:
        for name, files, _s in results:
            for rel, data in files.items():
                f = tmp / name / rel
                f.parent.mkdir(parents=True, exist_ok=True)
                f.write_bytes(data)
        doc = summary(tmp)
        (tmp / "summary.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    return doc


def _pooled(errors_csvs: list[Path]) -> dict[str, Any]:
    """The figures of every evaluated scan of these reports (``evaluate``'s errors.csv, read by
    :func:`~mapkit.evaluate.report.read_errors_csv`) taken together, as ``evaluate`` counts them
    for one recording: over the evaluated scans (a skip reason: not evaluated), a scan without a
    pose a miss; the heading's threshold only where the heading was estimated."""
    import numpy as np

    from mapkit.evaluate.metrics import POSE_SUCCESS
    from mapkit.evaluate.report import read_errors_csv

    tables = [read_errors_csv(p) for p in errors_csvs]
    err = np.concatenate([t.error_m[~t.skipped] for t in tables]) if tables else np.zeros(0)
    head = np.concatenate([t.heading_error_deg[~t.skipped] for t in tables]) if tables else np.zeros(0)
    loc = np.isfinite(err)
    max_m, max_deg = POSE_SUCCESS
    with np.errstate(invalid="ignore"):
        near = loc & (err <= max_m)
        turned = np.isfinite(head) & (np.abs(head) <= max_deg)
    estimated = bool(np.isfinite(head[loc]).any())
    n = int(err.size)
    return {
        "scans_evaluated": n,
        "localized": int(loc.sum()),
        f"within_{max_m:g}_m": float(near.sum() / n) if n else None,
        f"within_{max_m:g}_m_and_{max_deg:g}_deg": float((near & turned).sum() / n)
        if n and estimated
        else None,
        "position_error_m": {"median": float(np.median(err[loc])), "p99": float(np.percentile(err[loc], 99))}
        if loc.any()
        else None,
    }


def evaluate_recordings(
    bags: Sequence[str | Path],
    map_path: str | Path | None,
    out_dir: str | Path,
    *,
    model: str | Path | None = None,
    options: Any = None,
    cluster: str | None = None,
    force: bool = False,
    info: Callable[[str], None] | None = None,
) -> FleetResult:
    """``evaluate`` over many recordings (:func:`find_recordings`): ``out_dir/<recording>/`` holds
    each one's report as ``evaluate <recording> -o out_dir/<recording>`` writes it, and
    ``out_dir/summary.json`` the figures pooled over every evaluated scan (:func:`_pooled`: the
    shares within 0.25 m and within 0.25 m and 5°, position error median and p99) beside each
    recording's summary."""
    from mapkit import __version__
    from mapkit.evaluate.run import EvaluateOptions

    say = info or (lambda _msg: None)
    found, out = _checked(bags, map_path, out_dir, force)
    opts = replace(options or EvaluateOptions(), threads=1)
    m = None if map_path is None else str(map_path)
    md = None if model is None else str(model)
    results, seconds = _run(_evaluate_one, [(str(b), m, md, opts) for b in found], cluster, say)

    def summary(tmp: Path) -> dict[str, Any]:
        return {
            "tool": f"mapkit {__version__}", "map": m, "model": md, "cluster": cluster or "this machine",
            "recordings": len(results), "seconds": seconds,
            "pooled": _pooled([tmp / name / "errors.csv" for name, _f, _s in results]),
            "per_recording": {name: s for name, _f, s in results},
        }  # fmt: skip

    doc = _write(out, results, summary, force)
    return FleetResult(out, tuple(n for n, _f, _s in results), doc)
