"""Figures of a metric calibration (thesis Figures 30-31), written as PNG."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from plen_locate.metric_calibration.report import MetricCalibrationResult, _interval95


# ---------------------------------------------------------------------------------------------
# plots (thesis Figures 30-31)
# ---------------------------------------------------------------------------------------------
def plot_residual_histograms(result: MetricCalibrationResult, path) -> None:
    """Histograms of the x, y, z residuals with fitted normal curves and 95 % intervals (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    residual = result.residual_mm
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for k, (ax, axis) in enumerate(zip(axes, "xyz")):
        values = residual[:, k]
        ax.hist(values, bins=max(10, min(60, values.size // 15)), density=True, color="0.6", edgecolor="0.3")
        mu, sd = float(np.mean(values)), float(np.std(values))
        grid = np.linspace(values.min(), values.max(), 200)
        if sd > 0:
            ax.plot(grid, np.exp(-0.5 * ((grid - mu) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)), "r-", lw=1.5,
                    label=f"normal, sd {sd:.3g} mm")
        lo, hi = _interval95(values)
        for x in (lo, hi):
            ax.axvline(x, color="b", ls="--", lw=1)
        ax.set_title(f"({'abc'[k]}) {axis} residual, 95% in ({lo:+.3f}, {hi:+.3f}) mm", fontsize=9)
        ax.set_xlabel(f"{axis} detected - model [mm]")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("density")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_detected_vs_model(result: MetricCalibrationResult, path, which: Sequence[int] | None = None) -> None:
    """Detected dots (red) over the fitted grid (blue), in-plane and 3D views (PNG).

    ``which``: indices of the targets to show (default: the most frontal and the most tilted).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if which is None:
        tilts = [pose.tilt_deg for pose in result.poses]
        which = sorted({int(np.argmin(tilts)), int(np.argmax(tilts))})
    fig = plt.figure(figsize=(10, 4.5 * len(which)))
    for row, k in enumerate(which):
        target = result.targets[k]
        ax = fig.add_subplot(len(which), 2, 2 * row + 1)
        ax.plot(target.model_mm[:, 0], target.model_mm[:, 1], "bo", ms=6, mfc="none", label="model")
        ax.plot(target.detected_mm[:, 0], target.detected_mm[:, 1], "r.", ms=4, label="detected")
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_title(f"{target.source} (tilt {result.poses[k].tilt_deg:.1f} deg): in-plane view", fontsize=9)
        ax.legend(fontsize=8, loc="upper right", framealpha=0.9)
        ax3 = fig.add_subplot(len(which), 2, 2 * row + 2, projection="3d")
        ax3.scatter(target.model_mm[:, 0], target.model_mm[:, 2], target.model_mm[:, 1], facecolors="none",
                    edgecolors="b", s=30, depthshade=False, label="model")
        ax3.scatter(target.detected_mm[:, 0], target.detected_mm[:, 2], target.detected_mm[:, 1], c="r", s=5,
                    depthshade=False, label="detected")
        ax3.set_xlabel("x [mm]")
        ax3.set_ylabel("z [mm]")
        ax3.set_zlabel("y [mm]")
        ax3.invert_zaxis()
        ax3.view_init(elev=15, azim=-60)
        ax3.set_title("3D view", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
