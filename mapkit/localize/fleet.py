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

__all__ = ["FleetResult", "connect", "find_recordings", "localize_recordings"]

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
    from mapkit.fileio import atomic_directory, check_writable

    say = info or (lambda _msg: None)
    found = find_recordings(bags)
    out = Path(out_dir).expanduser()
    check_writable(out, force=force)
    if not Path(map_path).exists():
        raise UsageError(f"{map_path}: no such map")
    opts = replace(options or LocalizeOptions(), threads=1)
    client = None if cluster is None else connect(cluster)
    t0 = time.perf_counter()
    try:
        if client is None:
            say(f"fleet    {len(found)} recordings, one after another on this machine")
            results = []
            for i, b in enumerate(found):
                results.append(_one(str(b), str(map_path), opts))
                say(f"fleet    {i + 1} of {len(found)}: {results[-1][0]}")
        else:
            workers = len(client.scheduler_info().get("workers", {}))
            say(f"fleet    {len(found)} recordings on the Dask cluster {cluster} ({workers} workers)")
            futures = [client.submit(_one, str(b), str(map_path), opts, pure=False) for b in found]
            results = client.gather(futures)
    finally:
        if client is not None:
            cluster_obj = getattr(client, "cluster", None)
            client.close()
            if cluster_obj is not None and cluster is not None and cluster.startswith("local:"):
                cluster_obj.close()
    seconds = time.perf_counter() - t0
    per = {name: s for name, _f, s in results}
    total = {
        k: sum(int(s.get("counts", {}).get(k, 0)) for s in per.values())
        for k in ("scans", "localized", "confident", "ambiguous")
    }
    summary = {
        "tool": f"mapkit {__version__}", "map": str(map_path), "cluster": cluster or "this machine",
        "recordings": len(results), "seconds": seconds, "totals": total, "per_recording": per,
    }  # fmt: skip
    with atomic_directory(out, force=force) as tmp:
        for name, files, _s in results:
            d = tmp / name
            d.mkdir()
            for fname, data in files.items():
                (d / fname).write_bytes(data)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return FleetResult(out, tuple(n for n, _f, _s in results), summary)
