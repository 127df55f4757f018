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
