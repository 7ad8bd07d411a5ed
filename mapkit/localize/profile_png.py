"""The picture of a fitted sensor profile (``sensor.png`` beside ``sensor.yaml``; matplotlib,
imported inside the function).

Top row: real scans and synthetic scans made with the fitted profile at the same poses, in
the laser frame, over the map's own prediction. Bottom row: what was measured on the real
scans against the same measurement of the synthetic ones (:func:`mapkit.localize.fitsensor.measure`):
the range noise by range with the fitted curve, the no-return rate by range and by angle of
incidence, and the shares of beams that agree with the map, return nothing, read longer
(vanished structure) or shorter (objects the map lacks).
"""

from __future__ import annotations

import io
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from mapkit.occupancy.occmap import OccupancyMap
from mapkit.scans.scanner import ScannerModel

if TYPE_CHECKING:
    from mapkit.localize.fitsensor import Measurement

__all__ = ["profile_png"]


def profile_png(
    m: OccupancyMap,
    scanner: ScannerModel,
    real: Measurement,
    synth: Measurement,
    real_scans: NDArray[np.floating[Any]],
    synth_scans: NDArray[np.floating[Any]],
    T_map_laser: NDArray[np.float64],
    *,
    title: str = "",
    examples: int = 3,
) -> bytes:
    """PNG bytes of the profile's picture (module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mapkit.scans.raycast import Raycaster

    angles = scanner.angles_array()
    n = real_scans.shape[0]
    pick = np.unique(np.linspace(0, n - 1, examples + 2)[1:-1].round().astype(int))
    mapr = Raycaster(m).cast(T_map_laser[pick], angles, scanner.range_max_m, threads=1)
    fig = plt.figure(figsize=(16, 8.5))
    gs = fig.add_gridspec(2, 4)
    for k, i in enumerate(pick):
        ax = fig.add_subplot(gs[0, k])
        for r, colour, size, label in (
            (mapr[k], "0.75", 10.0, "map (raycast at the fix)"),
            (real_scans[i], "k", 3.0, "real scan"),
            (synth_scans[i], "tab:red", 3.0, "synthetic, fitted profile"),
        ):
            rr = np.asarray(r, dtype=np.float64)
            ok = np.isfinite(rr)
            ax.scatter(
                rr[ok] * np.cos(angles[ok]), rr[ok] * np.sin(angles[ok]), c=colour, s=size, label=label
            )
        ax.plot([0], [0], "b^", ms=6)
        ax.set_aspect("equal")
        ax.set_title(f"fix {i + 1} of {n} (laser frame, m)", fontsize=9)
        if k == 0:
            ax.legend(fontsize=7, loc="upper left", markerscale=2)
    ax = fig.add_subplot(gs[0, 3])
    _shares(ax, real, synth)

    ax = fig.add_subplot(gs[1, 0])
    for meas, c, label in ((real, "k", "real"), (synth, "tab:red", "synthetic")):
        nb = meas.noise_by_range
        ok = np.isfinite(nb[:, 1])
        ax.plot(nb[ok, 0], 100 * nb[ok, 1], "o-", c=c, label=label, ms=4)
    ax.set_xlabel("range (m)")
    ax.set_ylabel("range spread, robust sigma (cm)")
    ax.set_title("noise by range (beams within the threshold)", fontsize=9)
    ax.legend(fontsize=8)

    for col, edges, key, xlabel, title, log in (
        (1, real.range_edges_m, "rate_by_range", "map range (m)",
         "no return where the map has a surface, by range", True),
        (2, real.incidence_edges_deg, "rate_by_incidence", "angle of incidence on the wall (deg)",
         "no return by incidence", False),
    ):  # fmt: skip
        ax = fig.add_subplot(gs[1, col])
        mid = 0.5 * (edges[:-1] + edges[1:])
        for meas, c, label in ((real, "k", "real"), (synth, "tab:red", "synthetic")):
            ax.plot(mid, 100 * np.asarray(meas.stats["no_return"][key]), "o-", c=c, label=label, ms=4)
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("no return (%)")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8)

    ax = fig.add_subplot(gs[1, 3])
    bins = np.linspace(0, 0.6, 25).tolist()
    for vals, c, label in (
        (real.object_radius_m, "k", "objects, real"),
        (synth.object_radius_m, "tab:red", "objects, synthetic"),
        (real.vanished_width_m / 2, "tab:blue", "vanished half-width, real"),
        (synth.vanished_width_m / 2, "tab:orange", "vanished half-width, synthetic"),
    ):
        v = np.asarray(vals)
        v = v[np.isfinite(v)]
        if v.size:
            ax.hist(v, bins=bins, histtype="step", color=c, label=label, density=True)
    ax.set_xlabel("m")
    ax.set_title("object radius and vanished sector half-width", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle(f"sensor profile: {title}", fontsize=11)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _shares(ax: Any, real: Measurement, synth: Measurement) -> None:
    keys = ("agree", "no_return", "longer", "shorter")
    r = [real.stats["shares_of_beams_with_map_surface"][k] for k in keys]
    s = [synth.stats["shares_of_beams_with_map_surface"][k] for k in keys]
    extra = tuple(
        (f"scans with {what}", real.stats[block][key], synth.stats[block][key])
        for what, block, key in (
            ("objects", "objects", "scans_with_objects"),
            ("vanished", "vanished", "scans_with_vanished"),
        )
    )
    labels = [*keys, *(e[0] for e in extra)]
    r += [e[1] for e in extra]
    s += [e[2] for e in extra]
    x = np.arange(len(labels))
    ax.bar(x - 0.2, 100 * np.asarray(r), 0.4, color="k", label="real")
    ax.bar(x + 0.2, 100 * np.asarray(s), 0.4, color="tab:red", label="synthetic")
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("% of beams (first four) / of scans")
    ax.set_title("how beams depart from the map", fontsize=9)
    ax.legend(fontsize=8)
