"""A locator node's first frame compiles no numba kernel: ./plen setup's warm-up covers the frames nodes get.

etc_node reads a frame's pixels as a read-only view on the received message (`common.image_cdr`),
which numba types apart from a writable array: without that signature in the warm-up, the first
frame of a fresh clone's demo compiled frame_kernel again (26 s at load 11, #17.1).
"""
from __future__ import annotations

import numpy as np

from etc_synthetic import particles_in_view, small_setup


def test_read_only_frames_of_both_bit_depths_use_the_warmed_up_frame_kernel():
    from plen_locate.etc import frame_pass
    from plen_locate.etc.config import EtcConfig
    from plen_locate.etc.locator import EtcLocator

    setup = small_setup("macro_f2.4", size_px=256)
    rng = np.random.default_rng(5)
    white = setup.camera.render_white(rng)
    image = setup.camera.render(particles_in_view(setup, 5, rng), rng, frame_index=0).image
    locator = EtcLocator(setup.calibration, white.astype(np.float32), EtcConfig())
    from plen_locate.etc import large_spots

    frame_pass.warm_up()
    large_spots.warm_up()
    warmed = set(frame_pass.frame_kernel.signatures)
    warmed_recentre = set(large_spots.recentre_kernel.signatures)
    for frame in (image.astype(np.uint8), image.astype(np.uint16) * 16):
        view = np.frombuffer(frame.tobytes(), frame.dtype).reshape(frame.shape)  # as etc_node receives it
        assert not view.flags.writeable
        locator.locate(view)
    assert set(frame_pass.frame_kernel.signatures) == warmed, set(frame_pass.frame_kernel.signatures) - warmed
    # the large-spot pass (#15) ran on these frames with the warmed-up signature too
    assert locator.frame_pass.large_spot_ratio > 0
    assert set(large_spots.recentre_kernel.signatures) == warmed_recentre
