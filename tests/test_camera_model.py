"""Camera model: lattice geometry, projection, metric model against ground truth and the thesis."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from plen_locate.camera import (
    MetricModel,
    MicroLensArray,
    lens_type,
    main_lens_image_distance_mm,
    project_to_lenses,
    visible,
)
from plen_locate.presets import PRESETS, equal_blur_focus_depths, get_preset

R5_PITCH_PX = 40.28 / np.sqrt(3.0)


def ideal_array(angle_deg: float = 7.0, origin=(1010.3, 1017.8), radius=11.0) -> MicroLensArray:
    """A rotated ideal hex lattice of R5 pitch (rotation avoids axis-aligned special cases)."""
    a = np.radians(angle_deg)
    a1 = R5_PITCH_PX * np.array([np.cos(a), np.sin(a)])
    a2 = R5_PITCH_PX * np.array([np.cos(a + np.pi / 3), np.sin(a + np.pi / 3)])
    return MicroLensArray(np.array(origin), a1, a2, radius)


def random_model(rng: np.random.Generator, magnifying: bool = False) -> MetricModel:
    return MetricModel(
        focal_length_mm=rng.uniform(35, 110), focus_distance_mm=rng.uniform(480, 1200),
        mla_sensor_distance_mm=rng.uniform(0.3, 0.45, 3), x0_mm=rng.uniform(-3, 3), y0_mm=rng.uniform(-3, 3),
        k1=rng.uniform(-2e-4, 2e-4), k2=rng.uniform(-2e-6, 2e-6), d1=rng.uniform(-1e-4, 1e-4),
        d2=rng.uniform(-1e-6, 1e-6), dD=rng.uniform(0, 4), pixel_size_mm=0.0055, sensor_width_px=2048,
        sensor_height_px=1536, magnifying_conjugate=magnifying,
    )


# ---- lattice -------------------------------------------------------------------------------
def test_centres_and_types_follow_the_lattice_rule():
    mla = ideal_array()
    i, j = np.meshgrid(np.arange(-4, 5), np.arange(-3, 4), indexing="ij")
    centres = mla.centre(i, j)
    expected = mla.origin_px + i[..., None] * mla.a1_px + j[..., None] * mla.a2_px
    np.testing.assert_allclose(centres, expected, rtol=0, atol=1e-12)
    types = lens_type(i, j)
    assert types.dtype == np.int8
    np.testing.assert_array_equal(types, (i + 2 * j) % 3)
    assert lens_type(0, 0) == 0 and lens_type(1, 0) == 1 and lens_type(0, 1) == 2 and lens_type(-1, 0) == 2


def test_every_lens_has_six_nearest_neighbours_of_the_two_other_types():
    mla = ideal_array()
    table = mla.lenses(2048, 2048)
    inner = mla.lenses(2048, 2048, margin_px=3 * R5_PITCH_PX)
    for row in range(0, len(inner), 97):
        d = np.linalg.norm(table.centres_px - inner.centres_px[row], axis=1)
        nearest = np.argsort(d)[1:7]
        np.testing.assert_allclose(d[nearest], R5_PITCH_PX, rtol=1e-9)
        assert set(table.types[nearest].tolist()) == {0, 1, 2} - {int(inner.types[row])}
        assert np.bincount(table.types[nearest], minlength=3).tolist().count(3) == 2


def test_same_type_neighbours_are_the_six_closest_lenses_of_that_type():
    mla = ideal_array()
    offsets = mla.same_type_neighbour_offsets()
    assert offsets.shape == (6, 2) and offsets.dtype.kind == "i"
    assert len({tuple(o) for o in offsets}) == 6
    np.testing.assert_array_equal(lens_type(offsets[:, 0], offsets[:, 1]), 0)
    steps = mla.centre(offsets[:, 0], offsets[:, 1]) - mla.origin_px
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), np.sqrt(3) * R5_PITCH_PX, rtol=1e-12)
    # brute force: the six nearest type-0 lenses of lens (0, 0) are exactly these steps
    i, j = np.meshgrid(np.arange(-6, 7), np.arange(-6, 7), indexing="ij")
    same = (lens_type(i, j) == 0) & ~((i == 0) & (j == 0))
    cand = np.column_stack([i[same], j[same]])
    d = np.linalg.norm(mla.centre(cand[:, 0], cand[:, 1]) - mla.origin_px, axis=1)
    assert {tuple(c) for c in cand[np.argsort(d)[:6]]} == {tuple(o) for o in offsets}

    vectors = mla.same_type_vectors()
    assert vectors.shape == (2, 2)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), np.sqrt(3) * R5_PITCH_PX, rtol=1e-12)
    angle = np.degrees(np.arccos(vectors[0] @ vectors[1] / np.prod(np.linalg.norm(vectors, axis=1))))
    assert abs(abs(angle - 90) - 30) < 1e-9  # 60 or 120 degrees apart: a basis of the type lattice
    ij = np.rint(np.linalg.solve(mla.basis, vectors.T).T).astype(int)
    np.testing.assert_allclose(mla.centre(ij[:, 0], ij[:, 1]) - mla.origin_px, vectors, atol=1e-9)
    np.testing.assert_array_equal(lens_type(ij[:, 0], ij[:, 1]), 0)


def test_lenses_lists_exactly_the_centres_on_the_sensor():
    mla = ideal_array()
    for width, height, margin in ((2048, 2048, 0.0), (640, 480, 11.0), (100, 37, 5.5)):
        table = mla.lenses(width, height, margin)
        i, j = np.meshgrid(np.arange(-200, 200), np.arange(-200, 200), indexing="ij")
        c = mla.centre(i, j)
        lo = -0.5 + margin
        inside = (c[..., 0] >= lo) & (c[..., 0] <= width - 0.5 - margin) & (c[..., 1] >= lo) & (
            c[..., 1] <= height - 0.5 - margin)
        assert len(table) == int(inside.sum()) > 0
        assert {tuple(x) for x in table.ij.tolist()} == set(zip(i[inside].tolist(), j[inside].tolist()))
        np.testing.assert_allclose(table.centres_px, mla.centre(table.ij[:, 0], table.ij[:, 1]), atol=1e-12)
        np.testing.assert_array_equal(table.types, lens_type(table.ij[:, 0], table.ij[:, 1]))
        assert table.centres_px.dtype == np.float64 and table.ij.dtype == np.int64 and table.types.dtype == np.int8
    # the R5 has ~ (2048 / pitch)^2 * 2 / sqrt(3) lenses
    n = len(mla.lenses(2048, 2048))
    assert abs(n - 2048**2 / (R5_PITCH_PX**2 * np.sqrt(3) / 2)) < 0.01 * n


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_nearest_lens_matches_brute_force(name):
    rng = np.random.default_rng(11)
    mla = PRESETS[name].microlens
    points = rng.uniform(-30, 2078, size=(4000, 2))
    ij, centres = mla.nearest_lens(points)
    table = mla.lenses(2048, 2048, margin_px=-60)  # a ring of lenses beyond the sensor, for edge points
    best = np.concatenate([
        np.argmin(np.sum((chunk[:, None, :] - table.centres_px[None, :, :]) ** 2, axis=2), axis=1)
        for chunk in np.array_split(points, 40)
    ])
    np.testing.assert_array_equal(ij, table.ij[best])
    np.testing.assert_allclose(centres, table.centres_px[best], atol=1e-9)
    # points on (numerically) Voronoi edges are still assigned to a nearest lens
    edge = mla.origin_px + 0.5 * mla.a1_px
    _, c = mla.nearest_lens(edge[None])
    assert np.isclose(np.linalg.norm(c[0] - edge), 0.5 * np.linalg.norm(mla.a1_px))


def test_bad_lattices_are_refused():
    with pytest.raises(ValueError, match="parallel"):
        MicroLensArray([0, 0], [10, 0], [20, 0], 5)
    with pytest.raises(ValueError, match="radius_px"):
        MicroLensArray([0, 0], [10, 0], [5, 8.66], 0)
    with pytest.raises(ValueError, match="finite"):
        MicroLensArray([np.nan, 0], [10, 0], [5, 8.66], 4)


# ---- projection ----------------------------------------------------------------------------
def random_virtual_points(seed: int, sensor_px: int, n: int, position_px: tuple[float, float],
                          virtual_depth: tuple[float, float]):
    """An ideal array, its lens centres on a square sensor, ``n`` uniform points (px) and their virtual depths."""
    rng = np.random.default_rng(seed)
    mla = ideal_array()
    centres = mla.lenses(sensor_px, sensor_px).centres_px
    return mla, centres, rng.uniform(*position_px, size=(n, 2)), rng.uniform(*virtual_depth, size=n)


def test_projection_is_the_ray_through_the_lens_centre():
    _, centres, p, v = random_virtual_points(3, 400, 20, (50, 350), (1.5, 10))
    x = project_to_lenses(p, v, centres)
    assert x.shape == (20, len(centres), 2)
    # ray from the lens centre at v = 0 through the sensor image at v = 1 reaches p at depth v
    np.testing.assert_allclose(centres + v[:, None, None] * (x - centres), np.broadcast_to(p[:, None], x.shape),
                               atol=1e-9)
    # broadcasting: scalar depth, one point
    np.testing.assert_allclose(project_to_lenses(p[0], v[0], centres), x[0], atol=1e-12)


def test_visibility_counts_lenses_within_v_times_radius():
    mla, centres, p, v = random_virtual_points(5, 600, 50, (250, 350), (2, 9))
    mask = visible(project_to_lenses(p, v, centres), centres, mla.radius_px)
    distance = np.linalg.norm(p[:, None, :] - centres[None], axis=2)
    np.testing.assert_array_equal(mask, distance <= v[:, None] * mla.radius_px)
    # a point on a lens centre is seen by that lens at any depth
    assert visible(project_to_lenses(centres[7], 3.0, centres), centres, mla.radius_px)[7]
    # the number of lenses seeing a point grows like v^2 (hex density)
    expected = np.pi * (v * mla.radius_px) ** 2 / (R5_PITCH_PX**2 * np.sqrt(3) / 2)
    assert np.median(mask.sum(axis=1) / expected) == pytest.approx(1.0, abs=0.12)


# ---- metric model --------------------------------------------------------------------------
def test_thesis_table6_gives_b_l_and_the_464_6_mm_depth():
    model = PRESETS["macro_f2.4"].metric
    assert model.main_lens_image_distance_mm == pytest.approx(101.48, abs=0.005)
    # thesis ch. 5: a median depth of 464.6 mm "corresponds to a virtual depth between 9.35 and 9.64,
    # depending on which lens type"; B = 0.347 (type 2) and 0.334 (type 0).  Evaluated at the
    # distortion centre, where the field-curvature terms vanish, and at the sensor centre.
    x_c = model.principal_point_px[0] + model.x0_mm / model.pixel_size_mm
    y_c = model.principal_point_px[1] + model.y0_mm / model.pixel_size_mm
    for x, y in ((x_c, y_c), tuple(model.principal_point_px)):
        for v, t in ((9.35, 2), (9.64, 0)):
            assert model.mla_sensor_distance_mm[t] == {2: 0.347, 0: 0.334}[t]
            assert abs(model.image_to_object(x, y, v, t)[2] - 464.6) < 1.0


def test_eq19_roots_are_thin_lens_conjugates():
    for f, t in ((85.0, 624.82), (105.0, 485.69), (50.0, 200.0)):
        near = main_lens_image_distance_mm(f, t)
        far = main_lens_image_distance_mm(f, t, magnifying_conjugate=True)
        for b in (near, far):
            assert 1 / b + 1 / (t - b) == pytest.approx(1 / f, rel=1e-12)
        assert near <= t / 2 <= far and near + far == pytest.approx(t, rel=1e-12)
    with pytest.raises(ValueError, match="4 f"):
        main_lens_image_distance_mm(85.0, 300.0)


def test_image_to_object_matches_the_thin_lens_without_distortion():
    """With all distortion terms zero the model is a pinhole + thin lens: check it independently."""
    model = MetricModel(85.0, 624.82, [0.334, 0.336, 0.347], 0, 0, 0, 0, 0, 0, 0, 0.0055, 2048, 2048)
    rng = np.random.default_rng(8)
    x = rng.uniform(0, 2047, 200)
    y = rng.uniform(0, 2047, 200)
    v = rng.uniform(2, 9, 200)
    t = rng.integers(0, 3, 200)
    xm, ym, zm = model.image_to_object(x, y, v, t)
    b_l = model.main_lens_image_distance_mm
    image_distance = b_l + (v - 2) * np.array([0.334, 0.336, 0.347])[t]
    np.testing.assert_allclose(1 / zm + 1 / image_distance, 1 / 85.0, rtol=1e-12)
    # the chief ray through the lens centre is straight: object and image on one line, opposite sides
    sensor_xy = (np.column_stack([x, y]) - 1023.5) * 0.0055
    np.testing.assert_allclose(np.column_stack([xm, ym]) / zm[:, None], sensor_xy / image_distance[:, None],
                               rtol=1e-12, atol=1e-15)
    # frame: x_mm grows with x_px, y_mm with y_px, centre pixel on the axis
    x0, y0, z0 = model.image_to_object(1023.5, 1023.5, 4.0, 1)
    assert x0 == 0 and y0 == 0 and z0 > 0
    assert model.image_to_object(1500, 1023.5, 4.0, 1)[0] > 0 and model.image_to_object(1023.5, 1500, 4.0, 1)[1] > 0


def test_nearer_objects_have_larger_virtual_depth_and_type_b_matters():
    model = PRESETS["macro_f2.4"].metric
    z = np.linspace(470, 520, 11)
    for t in range(3):
        v = model.object_to_image(np.zeros_like(z), np.zeros_like(z), z, t)[2]
        assert np.all(np.diff(v) < 0)
    v_types = [float(model.object_to_image(0.0, 0.0, 480.0, t)[2]) for t in range(3)]
    # larger B_i -> smaller virtual depth for the same object point
    assert v_types[2] < v_types[1] < v_types[0]


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_round_trip_presets(name):
    model = PRESETS[name].metric
    rng = np.random.default_rng(21)
    x = rng.uniform(-50, 2100, 20000)
    y = rng.uniform(-50, 2100, 20000)
    v = rng.uniform(1.2, 14, 20000)
    t = rng.integers(0, 3, 20000)
    obj = model.image_to_object(x, y, v, t)
    back = model.object_to_image(*obj, t)
    for a, b in zip(back, (x, y, v)):
        assert np.max(np.abs(a - b)) < 1e-9
    # and object -> image -> object
    lo, hi = np.array(PRESETS[name].volume_mm).T
    pts = rng.uniform(lo, hi, size=(5000, 3))
    img = model.object_to_image(pts[:, 0], pts[:, 1], pts[:, 2], t[:5000])
    again = np.column_stack(model.image_to_object(*img, t[:5000]))
    assert np.max(np.abs(again - pts)) < 1e-9


@pytest.mark.parametrize("magnifying", [False, True])
def test_round_trip_random_models_and_broadcasting(magnifying):
    rng = np.random.default_rng(31 + magnifying)
    for _ in range(20):
        model = random_model(rng, magnifying)
        x = rng.uniform(-20, 2060, (40, 50))
        y = rng.uniform(-20, 1550, (40, 50))
        v = rng.uniform(1.5, 12, (40, 1))
        for t in (0, 1, 2, rng.integers(0, 3, (40, 50))):
            obj = model.image_to_object(x, y, v, t)
            assert obj[2].shape == (40, 50)
            back = model.object_to_image(*obj, t)
            np.testing.assert_allclose(back[0], x, rtol=0, atol=1e-9)
            np.testing.assert_allclose(back[1], y, rtol=0, atol=1e-9)
            np.testing.assert_allclose(back[2], np.broadcast_to(v, x.shape), rtol=0, atol=1e-9)
    scalar = model.image_to_object(1000.0, 900.0, 3.0, 1)
    assert all(np.ndim(c) == 0 for c in scalar)
    assert np.allclose(model.object_to_image(*scalar, 1), (1000.0, 900.0, 3.0), atol=1e-9)


def test_lens_type_validation_and_bad_models():
    model = PRESETS["macro_f2.4"].metric
    with pytest.raises(ValueError, match="lens_type"):
        model.image_to_object(0, 0, 3, 3)
    with pytest.raises(ValueError, match="lens_type"):
        model.image_to_object(0, 0, 3, 1.0)
    with pytest.raises(ValueError, match="4 f"):
        MetricModel(85.0, 300.0, [0.3] * 3, 0, 0, 0, 0, 0, 0, 0, 0.0055, 2048, 2048)
    with pytest.raises(ValueError, match="finite"):
        MetricModel(85.0, 624.0, [0.3] * 3, np.nan, 0, 0, 0, 0, 0, 0, 0.0055, 2048, 2048)
    with pytest.raises(ValueError, match="mla_sensor_distance_mm"):
        MetricModel(85.0, 624.0, [0.3, 0.3], 0, 0, 0, 0, 0, 0, 0, 0.0055, 2048, 2048)


def test_folding_distortion_is_reported_not_returned():
    base = PRESETS["macro_f2.4"].metric
    # k1 < 0 strong enough that x'' = x'(1 + k1 r^2) has a maximum inside the sensor: no inverse beyond it
    model = MetricModel(85.0, 624.82, [0.334, 0.336, 0.347], 0.0, 0.0, -0.02, 0.0, 0, 0, 0, 0.0055, 2048, 2048)
    assert base.k1 > 0
    x_max_mm = 1 / np.sqrt(3 * 0.02)  # d/dx' [x'(1 - 0.02 x'^2)] = 0
    peak = x_max_mm * (1 - 0.02 * x_max_mm**2)
    z = 500.0
    ratio = z / (z * 85.0 / (z - 85.0))
    with pytest.raises(ArithmeticError, match="did not converge"):
        model.object_to_image(1.05 * peak * ratio, 0.0, z, 0)


# ---- presets -------------------------------------------------------------------------------
def test_presets_reproduce_the_thesis_lattice_vectors():
    for name, vectors in (("macro_f2.4", [(40.28, -0.003), (20.14, 34.88)]),
                          ("vortex", [(40.28, -0.003), (20.14, 34.88)]),
                          ("micro_f26", [(0.011, 40.73), (35.26, 20.35)])):
        mla = PRESETS[name].microlens
        for vec in vectors:
            ij = np.linalg.solve(mla.basis, np.array(vec))
            assert np.allclose(ij, np.rint(ij), atol=1e-9), (name, vec, ij)
            ij = np.rint(ij).astype(int)
            assert lens_type(*ij) == 0
            assert tuple(ij) in {tuple(o) for o in mla.same_type_neighbour_offsets()}
        # lens (0, 0) is type 0 and near the sensor centre; radius below half the pitch
        assert np.all(np.abs(mla.origin_px - 1023.5) < 1.0)
        assert 0.4 * mla.pitch_px < mla.radius_px < 0.5 * mla.pitch_px
    # f/2.4 lattice columns are vertical, f/26 columns horizontal: the nearest neighbour on the axis
    for name, axis in (("macro_f2.4", 1), ("micro_f26", 0)):
        mla = PRESETS[name].microlens
        table = mla.lenses(2048, 2048)
        d = table.centres_px - mla.origin_px
        close = np.abs(np.linalg.norm(d, axis=1) - mla.pitch_px) < 0.2
        assert np.any(close & (np.abs(d[:, 1 - axis]) < 0.1))


def test_presets_volumes_and_focus_depths_are_consistent_with_the_model():
    for name, preset in PRESETS.items():
        model = preset.metric
        (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi) = preset.volume_mm
        assert x_lo < x_hi and y_lo < y_hi and 0 < z_lo < z_hi
        cx, cy = model.principal_point_px
        for t in range(3):
            assert float(model.object_to_image(0.0, 0.0, z_hi, t)[2]) == pytest.approx(2.0, abs=1e-9)
            assert float(model.object_to_image(0.0, 0.0, z_lo, t)[2]) > 2.0
        v = np.array(preset.best_focus_virtual_depth)
        assert np.all(np.diff(v) > 0) and 2.0 < v[0] and v[-1] < preset.max_virtual_depth
        assert preset.f_number in (2.4, 26.0) and all(d > 0 for d in preset.particle_diameters_mm)
    # the thesis's 6 x 6 x 2 mm micro volume needs the magnifying conjugate: ~5.2 mm wide view, not 24 mm
    micro = PRESETS["micro_f26"].metric
    width = np.ptp(micro.image_to_object(np.array([-0.5, 2047.5]), 1023.5, 2.0, 1)[0])
    assert 4.5 < width < 6.5
    assert float(micro.object_to_image(0.0, 0.0, PRESETS["micro_f26"].volume_mm[2][0], 1)[2]) < 7.5


def test_equal_blur_focus_depths_split_inverse_depth_evenly():
    v = np.array(equal_blur_focus_depths(9.35))
    edges = np.linspace(1 / 2.0, 1 / 9.35, 4)
    np.testing.assert_allclose(1 / v, 0.5 * (edges[:-1] + edges[1:]), rtol=1e-12)


def test_get_preset_returns_an_independent_copy_and_names_unknowns():
    preset = get_preset("macro_f2.4")
    preset.calibration.extra["touched"] = True
    assert "touched" not in PRESETS["macro_f2.4"].calibration.extra
    with pytest.raises(KeyError, match="macro_f2.4.*micro_f26.*vortex"):
        get_preset("macro")


def test_cores_import_without_rclpy():
    code = (
        "import sys\n"
        "sys.modules['rclpy'] = None\n"
        "import plen_locate.camera, plen_locate.calibration, plen_locate.presets, plen_locate.design\n"
        "assert not any(m == 'rclpy' or m.startswith('rclpy.') for m in sys.modules if sys.modules[m] is not None)\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
