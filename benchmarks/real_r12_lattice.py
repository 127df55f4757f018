"""The lattice fit on a real micro-lens array: COMPOTE's Raytrix R12 centres (tests/data/r12).

Prints our fit in both pitch conventions, libpleno's own model fitted to the same centres, the
published lattice (camera.js), residual percentiles, the local pitch in rings of field radius,
a radial (r^3) term fitted on top, and the mean residual per lens class.

    eval "$(./plen env 2>/dev/null)"; python benchmarks/real_r12_lattice.py
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from plen_locate.camera import MicroLensArray
from plen_locate.lattice_conventions import fit_row_aligned_mesh, row_aligned
from plen_locate.mla_calibration import fit_lattice, lattice_vectors

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "r12"
SENSOR_CENTRE_PX = np.array([(4080 - 1) / 2.0, (3068 - 1) / 2.0])


def _affine(ij: np.ndarray, centres: np.ndarray) -> MicroLensArray:
    design = np.column_stack([np.ones(len(ij)), ij])
    (origin, a1, a2), *_ = np.linalg.lstsq(design, centres, rcond=None)
    return MicroLensArray(origin, a1, a2, 1.0)


def main() -> None:
    """Print the tables."""
    table = np.loadtxt(DATA / "center-R12-A.csv", delimiter=",", skiprows=1)
    mesh = json.loads((DATA / "camera.js").read_text())["mia"]["mesh"]
    centres = table[:, 2:4]
    a1, a2 = lattice_vectors(centres)
    seed = centres[np.argmin(np.hypot(*(centres - SENSOR_CENTRE_PX).T))]
    origin, a1, a2, ij, used = fit_lattice(centres, seed, a1, a2, outlier_px=0.1 * np.linalg.norm(a1))
    ours = MicroLensArray(origin, a1, a2, 1.0)
    rows = row_aligned(ours)
    residual_xy = centres - origin - ij @ ours.basis.T
    residual = np.hypot(*residual_xy.T)
    p0, p1, theta, tx, ty = fit_row_aligned_mesh(table[:, 0], table[:, 1], centres)
    (q0, q1), = mesh["pitch"]
    rotation = np.array(mesh["pose"]["rotation"])
    published_theta = float(np.arctan2(rotation[1, 0], rotation[0, 0]))
    print(f"lenses {len(centres)}, used {int(used.sum())}")
    print(f"ours, nearest-neighbour lengths |a1| |a2| |a2-a1|: {np.linalg.norm(a1):.5f} {np.linalg.norm(a2):.5f} "
          f"{np.linalg.norm(a2 - a1):.5f} px")
    print(f"ours, libpleno convention p0 p1: {rows.row_pitch_px:.5f} {rows.across_pitch_px:.5f} px, rows at "
          f"{rows.rotation_rad:.3e} rad, shear {rows.shear_px:.5f} px")
    print(f"libpleno model on the same centres p0 p1: {p0:.5f} {p1:.5f} px, theta {theta:.3e} rad, "
          f"t ({tx:.3f}, {ty:.3f}) px")
    print(f"published camera.js p0 p1: {q0:.5f} {q1:.5f} px, theta {published_theta:.3e} rad")
    x0 = table[:, 0] + 0.5 * (table[:, 1] % 2 == 0)
    y0 = table[:, 1] * np.sin(np.pi / 3)
    t = np.array(mesh["pose"]["translation"][0])
    predicted = (rotation @ np.column_stack([q0 * x0, q1 * y0]).T).T + t
    off = np.hypot(*(centres - predicted).T)
    print("residual px        median   p95    p99    max")
    print(f"  ours             {np.median(residual):.3f}  {np.percentile(residual, 95):.3f}  "
          f"{np.percentile(residual, 99):.3f}  {residual.max():.3f}")
    print(f"  published        {np.median(off):.3f}  {np.percentile(off, 95):.3f}  {np.percentile(off, 99):.3f}  "
          f"{off.max():.3f}   mean offset {np.round((centres - predicted).mean(axis=0), 3).tolist()} px")
    radius = np.hypot(*(centres - SENSOR_CENTRE_PX).T)
    print("field radius px   lenses  p0 px      p1 px")
    for low, high in ((0, 600), (600, 1200), (1200, 1800), (1800, 2600)):
        ring = (radius >= low) & (radius < high)
        local = row_aligned(_affine(ij[ring], centres[ring]))
        print(f"  {low:4d}-{high:4d}       {int(ring.sum()):5d}  {local.row_pitch_px:.5f}  {local.across_pitch_px:.5f}")
    lattice = origin + ij @ ours.basis.T - SENSOR_CENTRE_PX
    r2 = np.sum(lattice**2, axis=1)
    n = len(centres)
    design = np.zeros((2 * n, 7))
    design[:n, 0:3] = np.column_stack([np.ones(n), ij])
    design[n:, 3:6] = design[:n, 0:3]
    design[:n, 6], design[n:, 6] = lattice[:, 0] * r2, lattice[:, 1] * r2
    target = np.concatenate([centres[:, 0], centres[:, 1]])
    solution, *_ = np.linalg.lstsq(design, target, rcond=None)
    rest = target - design @ solution
    rest = np.hypot(rest[:n], rest[n:])
    print(f"radial term k {solution[6]:.3e} px^-2: {solution[6] * 2000**3:.3f} px at r = 2000 px; residual median "
          f"{np.median(rest):.3f}, p95 {np.percentile(rest, 95):.3f} px with it")
    classes = np.mod(ij[:, 0] + 2 * ij[:, 1], 3)
    for k in range(3):
        print(f"class {k}: mean residual {np.round(residual_xy[classes == k].mean(axis=0), 3).tolist()} px, "
              f"median {np.median(residual[classes == k]):.3f} px")


if __name__ == "__main__":
    main()
