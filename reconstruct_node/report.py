"""Report PNGs of a reconstruction: per-marker coverage, residuals, trajectories, labelling events."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def write_report(out, rec, rate_hz: float, first_frame: int = 0) -> dict:
    """Write ``<stem>_coverage.png``, ``<stem>_residuals.png``, ``<stem>_trajectories.png``.

    Returns the paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    stem = out.with_suffix("")
    paths = {}
    X = rec.xyz_m
    T = X.shape[0]
    have = np.isfinite(X[..., 0])
    t = (first_frame + np.arange(T)) / rate_hz

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.bar(range(len(rec.labels)), 100 * have.mean(axis=0) if T else np.zeros(len(rec.labels)))
    ax.set_xticks(range(len(rec.labels)), rec.labels, rotation=60, fontsize=8)
    ax.set_ylabel("frames with the marker (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"coverage per marker ({T} frames)")
    fig.tight_layout()
    paths["coverage"] = str(stem) + "_coverage.png"
    fig.savefig(paths["coverage"], dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    r = rec.residual_m[np.isfinite(rec.residual_m)] * 1e3
    if r.size:
        ax.hist(r, bins=60, range=(0, max(float(np.percentile(r, 99.5)), 1e-3)))
    ax.set_xlabel("residual: RMS distance of the point to its rays (mm)")
    ax.set_ylabel("marker-frames")
    ax.set_title(f"residuals (median {np.median(r) if r.size else float('nan'):.3f} mm)")
    fig.tight_layout()
    paths["residuals"] = str(stem) + "_residuals.png"
    fig.savefig(paths["residuals"], dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for m, name in enumerate(rec.labels):
        for k in range(3):
            axes[k].plot(t, X[:, m, k], lw=0.8, label=name if k == 0 else None)
    for k, a in enumerate("xyz"):
        axes[k].set_ylabel(f"{a} (m)")
    for e in rec.events:
        if e.get("frame", -1) >= 0 and e["event"] != "initial":
            for a in axes:
                a.axvline((first_frame + e["frame"]) / rate_hz, color="0.7", lw=0.5, ls=":")
        elif e["event"] == "initial":
            for a in axes:
                a.axvline((first_frame + e["frame"]) / rate_hz, color="k", lw=0.8)
    axes[0].legend(ncol=6, fontsize=6, loc="upper left")
    axes[-1].set_xlabel("time (s); solid line: initial labelling, dotted: labelling events")
    axes[0].set_title("labelled trajectories")
    fig.tight_layout()
    paths["trajectories"] = str(stem) + "_trajectories.png"
    fig.savefig(paths["trajectories"], dpi=90)
    plt.close(fig)
    return paths
