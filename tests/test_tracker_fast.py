"""The tracker past a fixed search radius (issue #16) and bounded in cost (issue #19.4).

Identities are ground truth: rigid rotations written here and the seeded fast flows of
plen_driver.synth.fast_flows, with the locator's noise (0.02 mm in-plane, 0.4 mm z).
"""
import tracemalloc
import warnings

import numpy as np
import pytest

from plen_driver.synth.fast_flows import TurbulenceLikeFlow, observe
from plen_track.polyfit import evaluate
from plen_track.track_cli import main as track_main
from plen_track.track_store import TrackStore
from plen_track.tracker import LinkMethod, Tracker, TrackerConfig, track_table

NOISE_MM = np.array([0.02, 0.02, 0.4])


def _rotating(n, n_frames, omega, rng, half=(20.0, 20.0, 8.0)):
    """[(ids, noisy shuffled xyz)] of a rigid rotation about z at omega rad/frame."""
    start = rng.uniform(-np.array(half), np.array(half), (n, 3))
    out = []
    for f in range(n_frames):
        c, s = np.cos(omega * f), np.sin(omega * f)
        true = np.c_[c * start[:, 0] - s * start[:, 1], s * start[:, 0] + c * start[:, 1], start[:, 2]]
        ids = rng.permutation(n)
        out.append((ids, true[ids] + rng.normal(size=(n, 3)) * NOISE_MM))
    return out


def _link_truth(frames, results):
    correct = total = 0
    for f, result in enumerate(results):
        links = result.links
        ids_from = np.array([frames[ff][0][p] for ff, p in zip(links.from_frame, links.from_particle)], dtype=int)
        correct += int((frames[f][0][links.to_particle] == ids_from).sum())
        total += len(links)
    return correct, total


def test_displacements_beyond_the_search_radius_link_from_the_data():
    # up to 2.7 mm/frame at the rim (spacing ~3.7 mm), more than twice r_T = 1.2 mm: the thesis's
    # two-frame methods cannot reach most partners; the vote over one spacing and then the
    # tracked neighbours' field must
    rng = np.random.default_rng(5)
    frames = _rotating(500, 12, 0.1, rng)
    tracker = Tracker()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        results = [tracker.next_frame(xyz, f, f) for f, (_, xyz) in enumerate(frames)]
    correct, total = _link_truth(frames, results)
    assert total >= 0.9 * 500 * 11
    assert correct / total >= 0.97
    # links longer than r_T were made, and correctly
    long_links = 0
    for f in range(1, len(frames)):
        links = results[f].links
        step = np.linalg.norm(frames[f][1][links.to_particle] - frames[f - 1][1][links.from_particle], axis=1)
        long_links += int((step[links.from_frame == f - 1] > 1.5).sum())
    assert long_links > 1000
    methods = np.concatenate([r.links.method for r in results[1:3]])
    assert np.isin([LinkMethod.NEIGHBOURHOOD, LinkMethod.FIELD], methods).all()


@pytest.mark.parametrize("rim_mm_per_frame", [0.05, 0.5, 2.0])
def test_the_same_defaults_link_slow_and_fast_rotations(rim_mm_per_frame):
    # issue #16.3: 0.05 .. 2 mm/frame at the rim (20 mm), ~4 mm spacing, with the defaults; the
    # displacement-to-spacing ratio the tracker reports follows the motion it met
    rng = np.random.default_rng(13)
    frames = _rotating(800, 10, rim_mm_per_frame / 20.0, rng)
    tracker = Tracker()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        results = [tracker.next_frame(xyz, f, f) for f, (_, xyz) in enumerate(frames)]
    correct, total = _link_truth(frames, results)
    # (at 2 mm/frame a tentative track's line misses by 0.33 mm: 98.2 % without the parabola where three points bend)
    assert total >= 0.97 * 800 * 9 and correct / total >= 0.99
    spacing = (40.0 * 40.0 * 16.0 / 800) ** (1 / 3)
    # the 95th percentile of |step| over the disc: ~0.9 of the rim speed, plus the z noise (0.4 mm: ~0.3 spacings)
    ratio = results[-1].displacement_to_spacing
    assert 0.6 * rim_mm_per_frame / spacing < ratio < rim_mm_per_frame / spacing + 0.5


def test_turbulence_like_flow_links_correct_against_truth():
    flow = TurbulenceLikeFlow([(-15, 15), (-15, 15), (-15, 15)], n_particles=800, seed=3, max_speed_mm_per_frame=1.2,
                              smallest_length_mm=5.0)
    obs = observe(flow, 12, seed=3)
    bounds = np.searchsorted(obs.frame, np.arange(13))
    tracker = Tracker()
    correct = total = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for f in range(12):
            result = tracker.next_frame(obs.measured_xyz_mm[bounds[f]:bounds[f + 1]], f, f)
            links = result.links
            to_id = obs.particle_id[bounds[f] + links.to_particle]
            from_id = obs.particle_id[bounds[links.from_frame] + links.from_particle]
            correct += int((to_id == from_id).sum())
            total += len(links)
    assert total >= 0.85 * 800 * 11
    assert correct / total >= 0.97


def test_displacement_to_spacing_reported_and_warned():
    rng = np.random.default_rng(6)
    start = rng.uniform(-15, 15, (400, 3))                 # spacing ~4 mm
    shift = np.array([0.8, 0.0, 0.0])
    tracker = Tracker()
    results = [tracker.next_frame(start + f * shift + rng.normal(size=start.shape) * NOISE_MM, f, f) for f in range(4)]
    ratio = results[-1].displacement_to_spacing
    spacing = (30.0 ** 3 / 400) ** (1 / 3)
    assert 0.5 * 0.8 / spacing < ratio < 2.0 * 0.8 / spacing
    fast = Tracker(TrackerConfig(warn_displacement_spacings=0.05))
    with pytest.warns(RuntimeWarning, match="mean spacings per frame"):
        for f in range(3):
            fast.next_frame(start + f * shift, f, f)


def test_frame_span_is_not_iterated():
    iterated = []

    def progress(frames):
        for f in frames:
            iterated.append(f)
            yield f

    frame = np.array([0, 0, 10_000_000, 10_000_000])
    xyz = np.array([[0.0, 0, 850], [5.0, 0, 850], [0.1, 0, 850], [5.1, 0, 850]])
    raw = track_table(frame, xyz, progress=progress)
    assert len(iterated) == 2                          # the two frames with particles, not 1e7
    assert len(raw) == 0                               # a gap of 1e7 frames links nothing
    near = track_table(np.array([0, 0, 1, 1]), xyz)
    assert len(near) == 4


def test_track_cli_on_frames_zero_and_ten_million(tmp_path):
    path = tmp_path / "two_rows.csv"
    path.write_text("frame,x_mm,y_mm,z_mm\n0,1,2,850\n10000000,1.1,2,850\n")
    assert track_main([str(path), "-o", str(tmp_path / "tracks.csv"), "--quiet"]) == 0


def test_dense_frames_keep_bounded_candidate_lists():
    # 12k particles at ~1.2 mm spacing: within r_T's ellipsoid (z up to 24 mm) each particle has
    # hundreds of candidates; the bounded lists keep one frame pair within tens of MB
    rng = np.random.default_rng(7)
    start = rng.uniform([-6, -6, -30], [6, 6, 30], (12000, 3))
    tracker = Tracker()
    tracker.next_frame(start, 0, 0)
    tracemalloc.start()
    result = tracker.next_frame(start + [0.2, 0.0, 0.0] + rng.normal(size=start.shape) * NOISE_MM, 1, 1)
    peak_mb = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    assert peak_mb < 150
    assert len(result.links) > 0.8 * 12000


def test_track_store_prediction_fit_uses_the_newest_points():
    store = TrackStore(history=10)
    rows = store.add(1, 0)
    t = np.arange(14)
    path = np.c_[0.5 * t, 0.01 * t ** 3, np.zeros_like(t)].astype(float)   # the ring buffer wraps
    for f in t:
        store.append(rows, path[f][None], int(f), np.array([0]))
    coeffs = store.fit(rows, 14, 2, max_points=5)
    expected = np.polyfit(t[-5:] - 14, path[-5:, 1], 2)[::-1]
    np.testing.assert_allclose(coeffs[0, :, 1], expected, atol=1e-9)
    value, _ = evaluate(coeffs, np.zeros(1))
    assert abs(value[0, 0] - 7.0) < 1e-9


def test_field_estimate_recovers_an_affine_displacement_field():
    from plen_track.initialisation import field_estimate

    rng = np.random.default_rng(8)
    sources = rng.uniform(-10, 10, (300, 3))
    gradient = np.array([[0.05, -0.1, 0.0], [0.1, 0.02, 0.0], [0.0, 0.0, -0.03]])   # 1/frame

    def field(x):
        return np.array([1.5, -0.5, 0.2]) + x @ gradient.T

    queries = rng.uniform(-5, 5, (50, 3))
    est = field_estimate(queries, sources, field(sources), 12, 4, 8.0, 0.05, 0.1, 0.8)
    assert est.supported.all()
    # the ridge on the gradient costs a little of it: within 0.1 mm where the field varies by ~2 mm
    np.testing.assert_allclose(est.displacement_mm, field(queries), atol=0.1)
    far = field_estimate(np.array([[100.0, 0, 0]]), sources, field(sources), 12, 4, 8.0, 0.05, 0.1, 0.8)
    assert not far.near.any() and not far.supported.any()
