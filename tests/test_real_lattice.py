"""Our lattice fit on a real micro-lens array: the Raytrix R12 centres of COMPOTE (tests/data/r12)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from plen_locate.camera import MicroLensArray
from plen_locate.lattice_conventions import fit_row_aligned_mesh, row_aligned
from plen_locate.mla_calibration import MlaFit, fit_lattice, lattice_vectors

DATA = Path(__file__).parent / "data" / "r12"


@pytest.fixture(scope="module")
def r12():
    """The centres, the published mesh, our fitted lattice, its residuals (px) and the lenses it kept."""
    table = np.loadtxt(DATA / "center-R12-A.csv", delimiter=",", skiprows=1)
    mesh = json.loads((DATA / "camera.js").read_text())["mia"]["mesh"]
    centres = table[:, 2:4]
    a1, a2 = lattice_vectors(centres)
    pitch = float(np.linalg.norm(a1))
    seed = centres[np.argmin(np.hypot(*(centres - [2039.5, 1533.5]).T))]
    origin, a1, a2, ij, used = fit_lattice(centres, seed, a1, a2, outlier_px=0.1 * pitch)
    residual = np.hypot(*(centres - origin - ij @ np.column_stack([a1, a2]).T).T)
    return table, mesh, MicroLensArray(origin, a1, a2, 0.4 * pitch), residual, used


def test_fit_keeps_every_real_lens_and_reports_its_residuals(r12):
    """All 26,600 lenses stay in the fit, with the residual distribution of a real MLA."""
    table, _, _, residual, used = r12
    assert used.all() and used.size == 26600
    # residuals of a real MLA's centres (COMPOTE's binary-blob centroids of an f/5.6 white):
    # median 0.208, p95 0.443, max 1.444 px
    assert 0.15 < np.median(residual) < 0.25
    assert 0.35 < np.percentile(residual, 95) < 0.50
    assert residual.max() < 1.6


def test_fit_in_libpleno_convention_equals_libpleno_model_on_the_same_centres(r12):
    """Converted to libpleno's pitch definition, our fit is what libpleno's own model gives on these centres."""
    table, _, microlens, _, _ = r12
    ours = row_aligned(microlens)
    p0, p1, theta, _, _ = fit_row_aligned_mesh(table[:, 0], table[:, 1], table[:, 2:4])
    assert ours.row_pitch_px == pytest.approx(p0, abs=2e-5)
    assert ours.across_pitch_px == pytest.approx(p1, abs=5e-5)
    # libpleno turns rows and columns by one angle; our affine fit lets the row direction alone
    # carry it, which differs by the (tiny) shear of the real lattice: 9e-6 rad, 0.04 px over 4080 px
    assert ours.rotation_rad == pytest.approx(theta, abs=1.5e-5)
    assert abs(ours.shear_px) < 2e-3
    # our own pitch definition (|a2|) is not libpleno's p1: the lattice is 40 ppm taller than wide
    assert np.linalg.norm(microlens.a2_px) < p1 - 3e-4
    # what calibrate_mla writes for comparison with other tools
    fit = MlaFit(microlens, table[:, 2:4], np.zeros((len(table), 2), int), np.zeros(len(table)), np.ones(3), "auto", 0)
    assert fit.report()["row_aligned_pitch_px"] == [pytest.approx(p0, abs=2e-5), pytest.approx(p1, abs=5e-5)]


def test_fit_agrees_with_the_published_r12_lattice(r12):
    """camera.js was fitted on these (f/5.6) and the f/8 white's centres together, which we do not
    have; on the f/5.6 centres alone its own model gives p0 0.0005 px and p1 0.0015 px lower."""
    _, mesh, microlens, _, _ = r12
    ours = row_aligned(microlens)
    published_p0, published_p1 = mesh["pitch"][0]
    assert ours.row_pitch_px == pytest.approx(published_p0, abs=0.001)
    assert ours.across_pitch_px == pytest.approx(published_p1, abs=0.002)
    published_theta = np.arctan2(mesh["pose"]["rotation"][1][0], mesh["pose"]["rotation"][0][0])
    assert ours.rotation_rad == pytest.approx(published_theta, abs=1e-4)
