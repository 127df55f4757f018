"""Track views and velocity histograms are written as real, non-empty pictures."""
import cv2
import numpy as np

from plen_track.plots import plot_track_views, plot_velocity_histograms


def helices(n_tracks=20, n_frames=40):
    track_id = np.repeat(np.arange(n_tracks), n_frames)
    frame = np.tile(np.arange(n_frames), n_tracks)
    phase = 0.1 * frame + track_id
    radius = 5.0 + track_id * 0.5
    xyz = np.stack([radius * np.cos(phase), radius * np.sin(phase), 500 + 0.2 * frame], axis=1)
    velocity = np.stack([-radius * 0.1 * np.sin(phase), radius * 0.1 * np.cos(phase), np.full_like(phase, 0.2)], 1)
    return track_id, frame, xyz, velocity


def test_track_views_and_histograms_are_drawn(tmp_path):
    track_id, frame, xyz, velocity = helices()
    views = plot_track_views(track_id, frame, xyz, velocity, tmp_path / "views.png", fps=100.0)
    hist = plot_velocity_histograms(velocity, tmp_path / "hist.png", fps=100.0)
    for path in (views, hist):
        image = cv2.imread(str(path))
        assert image is not None and image.shape[0] > 300 and image.shape[1] > 800
        assert image.std() > 10, f"{path} looks blank"
    # the coloured lines use the colour map: some strongly non-grey pixels exist
    image = cv2.imread(str(views)).astype(int)
    assert (np.abs(image[..., 0] - image[..., 2]) > 60).sum() > 500


def test_many_tracks_are_thinned_to_the_longest(tmp_path):
    """max_tracks=5 draws exactly the picture of the five longest tracks alone."""
    track_id, frame, xyz, velocity = helices(n_tracks=50, n_frames=60)
    length = 5 + np.random.default_rng(4).permutation(50)   # 5..54 frames, the longest not the last ids
    keep_rows = frame < length[track_id]
    track_id, frame, xyz, velocity = track_id[keep_rows], frame[keep_rows], xyz[keep_rows], velocity[keep_rows]
    longest = np.argsort(length)[-5:]
    assert sorted(length[longest]) == [50, 51, 52, 53, 54] and not np.array_equal(np.sort(longest), np.arange(45, 50))
    thinned = cv2.imread(str(plot_track_views(track_id, frame, xyz, velocity, tmp_path / "thin.png", max_tracks=5)))
    only = np.isin(track_id, longest)
    alone = cv2.imread(str(plot_track_views(track_id[only], frame[only], xyz[only], velocity[only],
                                            tmp_path / "alone.png")))
    everything = cv2.imread(str(plot_track_views(track_id, frame, xyz, velocity, tmp_path / "all.png")))
    assert thinned.shape == alone.shape == everything.shape
    assert np.array_equal(thinned, alone)
    assert np.abs(thinned.astype(int) - everything).sum() > 1000    # thinning changed the picture
