"""A locator node's first frame compiles no numba kernel: ./plen setup's warm-up covers the frames nodes get.

etc_node reads a frame's pixels as a read-only view on the received message (`common.image_cdr`),
which numba types apart from a writable array: without that signature in the warm-up, the first
frame of a fresh clone's demo compiled frame_kernel again (26 s at load 11, #17.1).
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from etc_synthetic import particles_in_view, small_setup


def test_read_only_frames_of_both_bit_depths_use_the_warmed_up_frame_kernel():
    from plen_locate.etc import frame_pass, large_spots
    from plen_locate.etc.config import EtcConfig
    from plen_locate.etc.locator import EtcLocator

    setup = small_setup("macro_f2.4", size_px=256)
    rng = np.random.default_rng(5)
    white = setup.camera.render_white(rng)
    image = setup.camera.render(particles_in_view(setup, 5, rng), rng, frame_index=0).image
    # with the large-spot pass (#15) on, so that its kernel's signatures are checked too
    locator = EtcLocator(setup.calibration, white.astype(np.float32), EtcConfig(large_spot_ratio=2.0))
    frame_pass.warm_up()
    large_spots.warm_up()
    warmed = set(frame_pass.frame_kernel.signatures)
    warmed_recentre = set(large_spots.recentre_kernel.signatures)
    for frame in (image.astype(np.uint8), image.astype(np.uint16) * 16):
        view = np.frombuffer(frame.tobytes(), frame.dtype).reshape(frame.shape)  # as etc_node receives it
        assert not view.flags.writeable
        locator.locate(view)
    assert set(frame_pass.frame_kernel.signatures) == warmed, set(frame_pass.frame_kernel.signatures) - warmed
    assert set(large_spots.recentre_kernel.signatures) == warmed_recentre


REFOCUS_FIRST_SET = """
import numpy as np
from etc_synthetic import particles_in_view, small_setup
from plen_driver.synth.rxlive import refocus_outputs
from plen_locate import kernel_cache
from plen_locate.refocus.locator import RefocusLocator

setup = small_setup("macro_f2.4", size_px=512)
rng = np.random.default_rng(3)
_, truth = setup.camera.render(particles_in_view(setup, 20, rng), rng, frame_index=0)
outputs = refocus_outputs(setup.camera, truth, rng)
locator = RefocusLocator(setup.calibration)  # refocus_node builds it at start-up
built = kernel_cache.loaded_kernel_counts()
located = len(locator.locate(outputs.total_focus, outputs.depth_maps))
print(sum(built), located, sum(kernel_cache.loaded_kernel_counts()) - sum(built))
"""


def test_the_refocus_locator_loads_its_kernels_when_built_not_on_its_first_set():
    # a fresh process: in this one, other tests may have loaded the kernels already
    tests = Path(__file__).resolve().parent
    env = dict(os.environ, PYTHONPATH=f"{tests}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    out = subprocess.run([sys.executable, "-c", REFOCUS_FIRST_SET], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    at_build, located, on_first_set = (int(v) for v in out.stdout.split())
    assert at_build > 0 and located > 0  # its 2D centroid kernel, loaded (or compiled) when built
    assert on_first_set == 0  # the first set loaded and compiled nothing more
