"""ETC over the camera family (issue #15): the benchmark's truth and the merge's residual limit."""
import sys
from pathlib import Path

import numpy as np

from plen_driver.synth.family import draw_camera
from plen_locate.presets import get_preset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_etc_accuracy import particles_in_view  # noqa: E402


def test_the_benchmark_draws_particles_only_where_a_non_square_sensor_images_them():
    """Family cameras of 1936x1216 px: every true particle images inside the sensor's height too.

    Taking the width for the height kept particles imaged up to 2048 px down a 1216 px sensor:
    32 % of the truth could not be seen, the "54-70 % located on family cameras" of #15.
    """
    drawn = draw_camera(2)
    width, height = drawn.size_px
    assert (width, height) == (1936, 1216)
    particles = particles_in_view(drawn.camera, get_preset(drawn.preset), 400, np.random.default_rng(5),
                                  margin_px=20.0, volume_mm=drawn.volume_mm)
    x, y, v = drawn.metric.object_to_image(*particles.xyz_mm.T, 0)
    assert len(particles) == 400
    assert np.all((x >= 20.0) & (x <= width - 21.0)) and np.all((y >= 20.0) & (y <= height - 21.0))
    assert np.all(v >= 2.0)


def _estimates(xyz_mm, lens_type, residual_px, support):
    from plen_locate.etc.triangulation import TypeEstimates

    n = len(lens_type)
    expected = np.full(n, 10)
    return TypeEstimates(np.zeros((n, 2)), np.full(n, 5.0), np.asarray(lens_type), np.full(n, 6),
                         np.asarray(residual_px, float), np.full(n, 0.5), np.asarray(xyz_mm, float), np.arange(n),
                         expected, np.round(np.asarray(support) * expected).astype(np.int64))


def test_an_unconfirmed_estimate_is_judged_by_the_frames_own_residuals():
    """Spots with noisier centroids (defocus discs, rings) give real estimates residuals above 0.1 px.

    30 particles seen by types 1 and 2 (confirmed) with residuals of 0.095-0.10 px set type 2's typical
    residual; an unconfirmed type-2 estimate of 0.13 px and support 0.8 is then real (kept), one of
    0.35 px still a ghost (dropped). The fixed 0.1 px limit alone (factor 0) dropped both.
    """
    from etc_synthetic import small_setup
    from plen_locate.etc import EtcConfig, EtcLocator

    setup = small_setup(size_px=256)
    white = setup.camera.render_white(np.random.default_rng(3))
    rng = np.random.default_rng(4)
    xyz = np.column_stack([np.arange(30) * 3.0, np.zeros(30), np.full(30, 100.0)])
    lonely = np.array([[200.0, 0.0, 100.0], [300.0, 0.0, 100.0]])
    estimates = _estimates(np.vstack([xyz, xyz, lonely]), [1] * 30 + [2] * 30 + [2, 2],
                           np.r_[rng.uniform(0.095, 0.10, 60), 0.13, 0.35], np.r_[np.full(60, 0.9), 0.8, 0.8])
    kept = {}
    for factor in (0.0, EtcConfig().unconfirmed_residual_factor):
        locator = EtcLocator(setup.calibration, white, EtcConfig(unconfirmed_residual_factor=factor))
        table = locator.merge(estimates)
        kept[factor] = set(np.round(table["x_mm"]).astype(int)) & {200, 300}
    assert kept[0.0] == set()
    assert kept[EtcConfig().unconfirmed_residual_factor] == {200}
