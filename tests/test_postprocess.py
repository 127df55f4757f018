"""Post-processing (plen_track.postprocess): breaking, linkage, smoothing, on known trajectories."""
import numpy as np
import pytest

from plen_track.postprocess import (
    PostprocessConfig,
    accelerations,
    break_tracks,
    link_segments,
    postprocess,
    smooth_tracks,
)
from plen_track.tables import RawTracks
from plen_track.tracks_io import write_tracks_csv

NOISE_MM = np.array([0.02, 0.02, 0.4])


def _parabola(frames, x0, v, a):
    f = np.asarray(frames, dtype=float)[:, None]
    return x0 + v * f + 0.5 * a * f * f


def _table(tracks):
    """RawTracks from [(track_id, frames, xyz)]; detection = running row number."""
    ids = np.concatenate([np.full(len(fr), tid) for tid, fr, _ in tracks])
    frames = np.concatenate([np.asarray(fr) for _, fr, _ in tracks])
    xyz = np.concatenate([xyz for _, _, xyz in tracks])
    return RawTracks(ids.astype(np.int64), frames.astype(np.int64), xyz, np.arange(len(ids))).sorted()


def test_breaking_removes_an_injected_spike_and_nothing_else():
    rng = np.random.default_rng(11)
    frames = np.arange(30)
    xyz = _parabola(frames, np.array([1.0, 2.0, 3.0]), np.array([0.4, -0.2, 0.1]), np.array([0.01, 0.0, 0.0]))
    xyz += rng.normal(size=xyz.shape) * NOISE_MM
    spiked = xyz.copy()
    spiked[12] += [2.5, 0.0, 0.0]
    other = _parabola(frames, np.array([20.0, 0.0, 0.0]), np.array([0.3, 0.1, 0.0]), np.zeros(3))
    raw = _table([(0, frames, spiked), (1, frames, other)])
    broken, removed, splits = break_tracks(raw, threshold_mm_per_frame2=2.0, z_weight=0.22)
    assert removed == 1 and splits == 1
    assert 12 not in broken.detection[broken.track_id != broken.track_id[-1]]   # the spike row is gone
    kept_frames = broken.frame[broken.detection < 30]
    np.testing.assert_array_equal(np.sort(kept_frames), np.r_[0:12, 13:30])
    # the clean track is untouched and the spiked one became two segments
    assert len(np.unique(broken.track_id)) == 3
    assert accelerations(broken.frame, broken.xyz_mm, broken.track_id, 0.22).max() < 2.0
    # same noise without the spike: nothing happens
    clean, removed, splits = break_tracks(_table([(0, frames, xyz)]), 2.0, 0.22)
    assert removed == 0 and splits == 0 and len(clean) == 30


def test_breaking_cases_of_table_4():
    frames = np.arange(12)
    line = _parabola(frames, np.zeros(3), np.array([0.5, 0.0, 0.0]), np.zeros(3))
    # wrong link: the track jumps to another particle 3 mm away at frame 6 -> split between 5 and 6
    jumped = line.copy()
    jumped[6:] += [0.0, 3.0, 0.0]
    broken, removed, splits = break_tracks(_table([(0, frames, jumped)]), 2.0, 0.22)
    assert removed == 0 and splits == 1
    seg_frames = [broken.frame[broken.track_id == t].tolist() for t in np.unique(broken.track_id)]
    assert sorted(seg_frames) == [list(range(6)), list(range(6, 12))]
    # case 2: a bad first point is removed
    first_bad = line.copy()
    first_bad[0] += [0.0, 0.0, 30.0]
    broken, removed, _ = break_tracks(_table([(0, frames, first_bad)]), 2.0, 0.22)
    assert removed == 1 and broken.frame.min() == 1 and len(np.unique(broken.track_id)) == 1
    # case 1: a 3-point track with a bad acceleration is removed entirely
    three = line[:3].copy()
    three[1] += [0.0, 4.0, 0.0]
    broken, removed, _ = break_tracks(_table([(0, frames[:3], three)]), 2.0, 0.22)
    assert removed == 3 and len(broken) == 0


def test_linkage_bridges_an_injected_gap_and_leaves_raw_empty(tmp_path):
    rng = np.random.default_rng(12)
    frames = np.arange(40)
    xyz = _parabola(frames, np.array([0.0, 0.0, 10.0]), np.array([0.45, 0.1, -0.05]), np.array([0.0, 0.004, 0.0]))
    noisy = xyz + rng.normal(size=xyz.shape) * NOISE_MM
    keep = (frames < 18) | (frames > 20)                     # frames 18-20 lost: m = 4
    # a second particle nearby, moving the other way, must not be linked in
    other = _parabola(frames, np.array([9.0, 1.5, 10.0]), np.array([-0.45, 0.0, 0.0]), np.zeros(3))
    raw = _table([(5, frames[keep & (frames < 18)], noisy[keep & (frames < 18)]),
                  (9, frames[frames > 20], noisy[frames > 20]),
                  (7, frames, other)])
    config = PostprocessConfig()
    linked, links = link_segments(raw, config)
    assert links == 1
    assert len(np.unique(linked.track_id)) == 2
    ids_of_split_particle = np.unique(linked.track_id[np.isin(linked.detection, raw.detection[raw.track_id != 7])])
    assert ids_of_split_particle.tolist() == [5]            # the later segment took the earlier id
    assert np.unique(linked.track_id[np.isin(linked.detection, raw.detection[raw.track_id == 7])]).tolist() == [7]
    smoothed = smooth_tracks(linked, 10, 5)
    track = smoothed.track_id == smoothed.track_id[np.flatnonzero(smoothed.frame == 19)[0]]
    bridged = track & np.isin(smoothed.frame, [18, 19, 20])
    assert bridged.sum() == 3
    assert np.isnan(smoothed.xyz_raw_mm[bridged]).all() and (smoothed.detection[bridged] == -1).all()
    write_tracks_csv(smoothed, tmp_path / "tracks.csv")
    rows = [line.split(",") for line in (tmp_path / "tracks.csv").read_text().splitlines()[1:]]
    empty_raw = sorted(int(r[1]) for r in rows if r[5:8] == ["", "", ""])
    assert empty_raw == [18, 19, 20]
    # smoothed position on the bridged frames close to the truth (in-plane)
    np.testing.assert_allclose(smoothed.xyz_mm[bridged][:, :2], xyz[18:21, :2], atol=0.05)
    # without linkage the gap stays
    unlinked, n = link_segments(raw, PostprocessConfig(link_max_gap_frames=3))
    assert n == 0 and len(np.unique(unlinked.track_id)) == 3


@pytest.mark.parametrize("window", ["fixed", "adaptive"])
def test_smoothing_gives_exact_kinematics_of_a_parabola(window):
    frames = np.arange(3, 33)
    v, a = np.array([0.3, -0.2, 0.1]), np.array([0.02, 0.01, -0.03])
    xyz = _parabola(frames, np.array([1.0, 2.0, 30.0]), v, a)
    smoothed = smooth_tracks(_table([(0, frames, xyz)]), half_window_frames=6, window=window)
    np.testing.assert_array_equal(smoothed.frame, frames)
    np.testing.assert_allclose(smoothed.xyz_mm, xyz, atol=1e-9)
    np.testing.assert_allclose(smoothed.velocity_mm_per_frame, v + a * frames[:, None], atol=1e-9)
    np.testing.assert_allclose(smoothed.acceleration_mm_per_frame2, np.broadcast_to(a, xyz.shape), atol=1e-9)


@pytest.mark.parametrize("window", ["fixed", "adaptive"])
def test_smoothing_reduces_the_error_of_a_noisy_trajectory(window):
    rng = np.random.default_rng(13)
    frames = np.arange(120)
    v, a = np.array([0.3, 0.1, 0.05]), np.array([0.0, 0.002, 0.0])
    truth = _parabola(frames, np.zeros(3), v, a)
    noisy = truth + rng.normal(size=truth.shape) * NOISE_MM
    smoothed = smooth_tracks(_table([(0, frames, noisy)]), half_window_frames=10, window=window)
    raw_error = np.abs(noisy - truth)
    smooth_error = np.abs(smoothed.xyz_mm - truth)
    assert (np.sqrt((smooth_error ** 2).mean(0)) < 0.45 * np.sqrt((raw_error ** 2).mean(0))).all()
    raw_velocity_error = np.abs(np.diff(noisy, axis=0) - np.diff(truth, axis=0))
    smooth_velocity_error = np.abs(smoothed.velocity_mm_per_frame - (v + a * frames[:, None]))
    ratio = np.percentile(raw_velocity_error, 95, axis=0) / np.percentile(smooth_velocity_error, 95, axis=0)
    assert (ratio > 5).all()


def test_short_tracks_dropped_and_postprocess_counts():
    frames = np.arange(4)
    short = _parabola(frames, np.zeros(3), np.array([0.3, 0, 0]), np.zeros(3))
    long_frames = np.arange(10)
    long = _parabola(long_frames, np.array([0.0, 10.0, 0.0]), np.array([0.3, 0, 0]), np.zeros(3))
    tracks, stats = postprocess(_table([(0, frames, short), (1, long_frames, long)]))
    assert stats.tracks_out == 1 and stats.tracks_dropped_short == 1 and len(tracks) == 10
    assert stats.points_in == 14 and stats.points_out == 10 and stats.bridged_points == 0
    with pytest.raises(ValueError, match="smoothing_half_window_frames"):
        PostprocessConfig(smoothing_half_window_frames=1)


def test_smoothing_outlier_rejection_in_z():
    rng = np.random.default_rng(14)
    frames = np.arange(80)
    truth = _parabola(frames, np.array([0.0, 0.0, 50.0]), np.array([0.3, 0.1, 0.05]), np.zeros(3))
    noisy = truth + rng.normal(size=truth.shape) * NOISE_MM
    ghosts = rng.choice(80, 6, replace=False)
    noisy[ghosts, 2] += rng.choice([-8.0, 8.0], 6)          # wrong depths of the locator
    raw = _table([(0, frames, noisy)])
    plain = smooth_tracks(raw, 10, window="fixed")
    robust = smooth_tracks(raw, 10, outlier_sigma=4.0, window="fixed")
    def error(s):
        return np.sqrt(((s.xyz_mm[:, 2] - truth[:, 2]) ** 2).mean())

    assert error(robust) < 0.5 * error(plain)
    np.testing.assert_array_equal(robust.xyz_raw_mm, plain.xyz_raw_mm)   # raw values are kept
    # without outliers the rejection changes little
    clean = _table([(0, frames, truth + rng.normal(size=truth.shape) * NOISE_MM)])
    ratio = (error(smooth_tracks(clean, 10, outlier_sigma=4.0, window="fixed"))
             / error(smooth_tracks(clean, 10, window="fixed")))
    assert 0.8 < ratio < 1.2
    # the adaptive window rejects them as well
    adaptive = smooth_tracks(raw, outlier_sigma=4.0, window="adaptive")
    assert error(adaptive) < 0.5 * error(smooth_tracks(raw, window="adaptive"))


def _circling(frames, radius_mm, rad_per_frame, z_speed_mm_per_frame=0.05):
    """A particle on a helix around the z axis (vortex-core-like in-plane motion): xyz and exact velocity."""
    phase = rad_per_frame * np.asarray(frames, dtype=float)
    z_mm = 40.0 + z_speed_mm_per_frame * phase / rad_per_frame
    xyz = np.c_[radius_mm * np.cos(phase), radius_mm * np.sin(phase), z_mm]
    velocity = np.c_[-radius_mm * rad_per_frame * np.sin(phase), radius_mm * rad_per_frame * np.cos(phase),
                     np.full(len(phase), z_speed_mm_per_frame)]
    return xyz, velocity


def _v95(error):
    lo, hi = np.percentile(error, [2.5, 97.5], axis=0)
    return (hi - lo) / 2


def test_adaptive_window_follows_a_curved_noisy_track_better_than_the_fixed_one():
    rng = np.random.default_rng(15)
    frames = np.arange(100)
    tracks, truth_velocity = [], []
    # slow (0.1 mm/frame) to vortex-core fast (1 mm/frame at 0.3 rad/frame)
    for k, (radius_mm, rad_per_frame) in enumerate(((10.0, 0.01), (5.0, 0.1), (3.33, 0.3))):
        xyz, velocity = _circling(frames, radius_mm, rad_per_frame)
        tracks.append((k, frames, xyz + rng.normal(size=xyz.shape) * NOISE_MM))
        truth_velocity.append(velocity)
    truth_velocity = np.concatenate(truth_velocity)
    raw = _table(tracks)
    fixed = smooth_tracks(raw, 10, window="fixed")
    adaptive = smooth_tracks(raw, window="adaptive")
    fixed_v95 = _v95(fixed.velocity_mm_per_frame - truth_velocity)
    adaptive_v95 = _v95(adaptive.velocity_mm_per_frame - truth_velocity)
    assert (adaptive_v95[:2] < 0.5 * fixed_v95[:2]).all()          # the fixed window's bias is gone in-plane
    assert adaptive_v95[2] <= 1.05 * fixed_v95[2]                  # z (a straight line in z) not worse
    # the fast track got short windows, the slow one long windows
    from plen_track.adaptive_window import adaptive_quadratic_fits
    slots = np.arange(len(raw))
    lo, hi = (slots // 100) * 100, (slots // 100) * 100 + 100
    *_, chosen, sigma = adaptive_quadratic_fits(raw.xyz_mm, np.ones(len(raw), bool), raw.track_id, lo, hi, 2, 20)
    np.testing.assert_allclose(sigma, NOISE_MM, rtol=0.2)
    interior = (slots % 100 >= 20) & (slots % 100 < 80)
    slow, fast = np.median(chosen[interior & (slots < 100), :2]), np.median(chosen[interior & (slots >= 200), :2])
    assert fast <= 6 and slow >= 12


def test_adaptive_window_on_a_straight_line_is_no_worse_than_the_fixed_one():
    rng = np.random.default_rng(16)
    frames = np.arange(80)
    v = np.array([0.5, -0.3, 0.1])
    tracks, truth_velocity = [], []
    for k in range(20):
        xyz = _parabola(frames, np.array([k * 3.0, 0.0, 40.0]), v, np.zeros(3))
        tracks.append((k, frames, xyz + rng.normal(size=xyz.shape) * NOISE_MM))
        truth_velocity.append(np.broadcast_to(v, xyz.shape))
    truth_velocity = np.concatenate(truth_velocity)
    raw = _table(tracks)
    fixed_v95 = _v95(smooth_tracks(raw, 10, window="fixed").velocity_mm_per_frame - truth_velocity)
    adaptive_v95 = _v95(smooth_tracks(raw, window="adaptive").velocity_mm_per_frame - truth_velocity)
    assert (adaptive_v95 <= fixed_v95).all()


def test_adaptive_window_across_bridged_frames():
    rng = np.random.default_rng(17)
    frames = np.arange(60)
    xyz, velocity = _circling(frames, 5.0, 0.1)
    noisy = xyz + rng.normal(size=xyz.shape) * NOISE_MM
    keep = (frames < 25) | (frames > 28)                    # frames 25-28 bridged by linkage
    raw = _table([(3, frames[keep], noisy[keep])])
    smoothed = smooth_tracks(raw, window="adaptive")
    fixed = smooth_tracks(raw, 10, window="fixed")
    np.testing.assert_array_equal(smoothed.frame, frames)
    bridged = ~keep
    assert (smoothed.detection[bridged] == -1).all() and np.isnan(smoothed.xyz_raw_mm[bridged]).all()
    assert np.isfinite(smoothed.velocity_mm_per_frame).all() and np.isfinite(smoothed.xyz_mm).all()
    # on the bridged frames position and in-plane velocity follow the circle, the velocity better
    # than with the fixed window (whose +-10 frames cut across a sixth of the circle)
    assert np.abs(smoothed.xyz_mm[bridged, :2] - xyz[bridged, :2]).max() < 0.1
    velocity_error = np.abs(smoothed.velocity_mm_per_frame[bridged, :2] - velocity[bridged, :2]).max()
    assert velocity_error < 0.02
    assert velocity_error < 0.5 * np.abs(fixed.velocity_mm_per_frame[bridged, :2] - velocity[bridged, :2]).max()


def test_adaptive_smoothing_config_and_chain():
    with pytest.raises(ValueError, match="smoothing_window"):
        PostprocessConfig(smoothing_window="gaussian")
    with pytest.raises(ValueError, match="smoothing_min_half_window_frames"):
        PostprocessConfig(smoothing_min_half_window_frames=8, smoothing_max_half_window_frames=5)
    assert PostprocessConfig().smoothing_window == "adaptive"
    rng = np.random.default_rng(18)
    frames = np.arange(50)
    xyz, _ = _circling(frames, 3.0, 0.2)
    raw = _table([(0, frames, xyz + rng.normal(size=xyz.shape) * NOISE_MM)])
    chained, _ = postprocess(raw, PostprocessConfig(smoothing_window="fixed", smoothing_half_window_frames=4))
    direct = smooth_tracks(raw, 4, window="fixed")
    np.testing.assert_allclose(chained.velocity_mm_per_frame, direct.velocity_mm_per_frame)
    chained, _ = postprocess(raw, PostprocessConfig(smoothing_max_half_window_frames=12))
    direct = smooth_tracks(raw, window="adaptive", max_half_window_frames=12)
    np.testing.assert_allclose(chained.velocity_mm_per_frame, direct.velocity_mm_per_frame)


def test_adaptive_window_on_a_sparse_track_falls_back_to_the_widest_fit():
    # 6 points 6 frames apart (linkage gaps of 5): no +-20 window holds 5 of them at the ends,
    # where the fixed rule over +-20 takes over; a parabola is still reproduced exactly
    frames = np.arange(0, 31, 6)
    v, a = np.array([0.3, -0.2, 0.1]), np.array([0.02, 0.01, -0.03])
    xyz = _parabola(frames, np.array([1.0, 2.0, 30.0]), v, a)
    smoothed = smooth_tracks(_table([(0, frames, xyz)]), window="adaptive")
    every = np.arange(31)
    np.testing.assert_array_equal(smoothed.frame, every)
    np.testing.assert_allclose(smoothed.xyz_mm, _parabola(every, np.array([1.0, 2.0, 30.0]), v, a), atol=1e-8)
    np.testing.assert_allclose(smoothed.velocity_mm_per_frame, v + a * every[:, None], atol=1e-8)
