"""The deblended centroids of overlapping particle images (plen_locate.etc.deblend, issue #15)."""
import numpy as np

from plen_locate.etc import deblend

SIGMA_PX = 0.9


def _frame(spots_xy_px, amplitudes, size=48):
    """A band-passed-like frame of Gaussian spots (sigma 0.9 px), all in lens 0."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    image = np.zeros((size, size))
    for (x, y), a in zip(spots_xy_px, amplitudes):
        image += a * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * SIGMA_PX ** 2))
    return image.astype(np.float32), np.zeros((size, size), np.int32)


def _centroid(image, xy_px, radius_px=2.5):
    """The frame pass's kind of centroid: intensity-weighted, in a disc around the nearest pixel."""
    yy, xx = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    x0, y0 = np.rint(xy_px)
    window = np.hypot(xx - x0, yy - y0) <= radius_px
    w = image * window
    return np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()


def _run(image, lens_map, xy, predicted=np.zeros((0, 2)), compiled=True):
    return deblend.deblend(image, lens_map, xy, np.zeros(len(xy), np.int64), predicted,
                           np.zeros(len(predicted), np.int64), 1, own_px=deblend.OWN_PX, reach_px=deblend.REACH_PX,
                           sigma_px=0.8, radius_px=2.5, iterations=deblend.ITERATIONS,
                           max_shift_px=deblend.MAX_SHIFT_PX, compiled=compiled)


def test_a_hidden_neighbour_predicted_by_the_estimates_no_longer_pulls_the_centroid():
    """A spot 2.4 px from a brighter one that has no image of its own: its centroid is pulled ~0.4 px towards
    it; with the neighbour's predicted position the pull falls below half."""
    truth = np.array([[20.3, 20.1], [22.7, 20.5]])
    image, lens_map = _frame(truth, [0.6, 1.0])
    measured = _centroid(image, truth[0])[None]
    before = np.hypot(*(measured[0] - truth[0]))
    assert before > 0.3
    xy, moved, hidden = _run(image, lens_map, measured, predicted=truth[1:])
    assert (moved, hidden) == (1, 1)
    assert np.hypot(*(xy[0] - truth[0])) < 0.5 * before
    alone, moved, _ = _run(image, lens_map, measured)  # nothing predicted, nothing to share with: unchanged
    assert moved == 0 and np.array_equal(alone, measured)


def test_two_detected_overlapping_images_are_pulled_apart_towards_their_spots():
    """Two detected images 2.6 px apart: each measured centroid is pulled towards the other; deblended, both
    move closer to their own spot; a prediction on an image (its own particle) is no hidden spot."""
    truth = np.array([[20.2, 24.0], [22.8, 24.3]])
    image, lens_map = _frame(truth, [1.0, 0.8])
    measured = np.array([_centroid(image, t) for t in truth])
    xy, moved, hidden = _run(image, lens_map, measured, predicted=measured + 0.1)
    assert (moved, hidden) == (2, 0)
    before = np.hypot(*(measured - truth).T)
    after = np.hypot(*(xy - truth).T)
    assert np.all(after < 0.5 * before)


def test_the_kernel_matches_its_reference():
    """Seeded random spots and predictions in two lenses: compiled and reference centroids and counts agree."""
    rng = np.random.default_rng(7)
    truth = rng.uniform(8, 40, (14, 2))
    image, lens_map = _frame(truth, rng.uniform(0.3, 1.0, 14))
    lens_map[:, 24:] = 1
    lens_map[:3] = -1
    detected = np.array([_centroid(image, t) for t in truth[:10]])
    lens = (detected[:, 0] >= 23.5).astype(np.int64)
    predicted = truth[8:] + rng.normal(0, 0.2, (6, 2))
    predicted_lens = (predicted[:, 0] >= 23.5).astype(np.int64)
    results = [deblend.deblend(image, lens_map, detected, lens, predicted, predicted_lens, 2, own_px=0.6,
                               reach_px=6.0, sigma_px=0.8, radius_px=2.5, iterations=3, max_shift_px=0.7,
                               compiled=compiled) for compiled in (True, False)]
    (xy, moved, hidden), (xy_ref, moved_ref, hidden_ref) = results
    assert moved > 0 and (moved, hidden) == (moved_ref, hidden_ref)
    np.testing.assert_allclose(xy, xy_ref, atol=1e-9)
