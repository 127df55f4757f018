"""The 3D track animation: as many pictures as promised, each showing its own group of frames."""
import numpy as np
from PIL import Image, ImageSequence

from plen_track.plots import animate_tracks_3d, animation_frames


def straight_tracks(frames_of_track: dict[int, range], speed_mm_per_frame: float = 0.5):
    """Tracks along x at 500 mm depth, one per id, over the given frames (rows sorted by track, frame)."""
    rows = [(tid, f) for tid, frames in frames_of_track.items() for f in frames]
    track_id = np.array([r[0] for r in rows])
    frame = np.array([r[1] for r in rows])
    xyz = np.stack([speed_mm_per_frame * frame - 10, 3.0 * track_id - 5, 500 + 0.1 * frame], axis=1)
    velocity = np.tile([speed_mm_per_frame, 0.0, 0.1], (len(rows), 1)) * (1 + track_id[:, None])
    return track_id, frame, xyz, velocity


def pictures(path) -> list[np.ndarray]:
    with Image.open(path) as gif:
        return [np.asarray(picture.convert("RGB")).astype(int) for picture in ImageSequence.Iterator(gif)]


def coloured_pixels(picture: np.ndarray) -> int:
    """Strongly coloured pixels left of the colour bar (the track lines; axes and text are grey)."""
    plot = picture[:, : int(picture.shape[1] * 0.7)]
    return int(((plot.max(axis=2) - plot.min(axis=2)) > 80).sum())


def test_animation_frames_cover_the_run_within_the_cap():
    assert animation_frames(0, 39, 8).tolist() == [4, 9, 14, 19, 24, 29, 34, 39]
    assert animation_frames(0, 99, 7).tolist() == [14, 29, 44, 59, 74, 89, 99]
    assert animation_frames(5, 9, 60).tolist() == [5, 6, 7, 8, 9]


def test_each_picture_shows_its_group_of_frames(tmp_path):
    # one track early (frames 0-9), one late (30-39): the groups between them are empty
    track_id, frame, xyz, velocity = straight_tracks({0: range(0, 10), 1: range(30, 40)})
    path = animate_tracks_3d(track_id, frame, xyz, velocity, tmp_path / "tracks.gif", fps=100.0, max_frames=8,
                             window_frames=5)
    shown = pictures(path)
    assert len(shown) == 8                                          # ends 4, 9, ..., 39
    assert shown[0].shape[0] >= 400 and shown[0].shape[1] >= 500
    lines = [coloured_pixels(p) for p in shown]
    assert min(lines[0], lines[1], lines[6], lines[7]) > 15, lines   # groups with segments (short: 5 frames)
    assert max(lines[2:6]) < 5, lines                                # frames 10-29: no track there
    for a, b in zip(shown, shown[1:]):                               # the view turns: every picture differs
        assert np.abs(a - b).mean() > 0.5


def test_the_cap_holds_for_a_long_run_and_many_tracks(tmp_path):
    track_id, frame, xyz, velocity = straight_tracks({tid: range(tid % 7, 100) for tid in range(30)})
    path = animate_tracks_3d(track_id, frame, xyz, velocity, tmp_path / "long.gif", max_frames=7, max_tracks=5,
                             dpi=40)
    assert len(pictures(path)) == 7


def test_no_tracks_gives_one_empty_picture(tmp_path):
    empty = np.zeros(0, np.int64)
    path = animate_tracks_3d(empty, empty, np.zeros((0, 3)), np.zeros((0, 3)), tmp_path / "none.gif", dpi=40)
    assert len(pictures(path)) == 1
