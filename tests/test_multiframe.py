"""The offline chain's multi-frame decisions (plen_track.multiframe): forward and backward passes reconciled.

Identities are ground truth: hand-made tracks, and the seeded turbulence-like flow of
plen_driver.synth.fast_flows with the locator's noise (0.02 mm in-plane, 0.4 mm z, 3 % missed).
"""
import warnings

import numpy as np
import pytest

from plen_driver.synth.fast_flows import TurbulenceLikeFlow, observe
from plen_track.matching import greedy_one_to_one, optimal_one_to_one
from plen_track.multiframe import (
    MultiFrameConfig,
    PassLinks,
    backward_track_table,
    chain_links,
    link_costs,
    multiframe_track_table,
    pass_links,
    reconcile,
    with_chain_context,
)
from plen_track.tables import RawTracks
from plen_track.tracker import track_table


def _correct_links(raw: RawTracks, identity: np.ndarray) -> tuple[int, int]:
    raw = raw.sorted()
    same = raw.track_id[1:] == raw.track_id[:-1]
    ok = identity[raw.detection[1:]] == identity[raw.detection[:-1]]
    return int((same & ok).sum()), int(same.sum())


def _two_parallel_particles(n_frames=8, gap_mm=0.3):
    """Detections of two particles 0.3 mm apart moving 1 mm/frame in x: row 2 t + k is particle k at frame t."""
    t = np.repeat(np.arange(n_frames), 2)
    k = np.tile([0, 1], n_frames)
    xyz = np.c_[t * 1.0, k * gap_mm, np.zeros(2 * n_frames)]
    return t, k, xyz


def test_chain_links_labels_each_chain_by_its_first_detection():
    # 0 -> 2 -> 4, 1 -> 3; 5 on no link
    label = chain_links(6, np.array([2, 0, 1]), np.array([4, 2, 3]))
    assert label.tolist() == [0, 1, 0, 1, 0, -1]


def test_pass_links_carry_the_tracks_points_on_either_side():
    raw = RawTracks(np.zeros(4, np.int64), np.arange(4), np.zeros((4, 3)), np.array([10, 11, 12, 13]))
    links = pass_links(raw, context=2)
    assert links.earlier.tolist() == [10, 11, 12] and links.later.tolist() == [11, 12, 13]
    assert links.before.tolist() == [[-1, -1], [10, -1], [11, 10]]
    assert links.after.tolist() == [[12, 13], [13, -1], [-1, -1]]


def test_backward_pass_returns_recorded_frames():
    t, k, xyz = _two_parallel_particles()
    raw = backward_track_table(t, xyz)
    assert np.array_equal(np.sort(raw.frame), np.sort(t))
    correct, total = _correct_links(raw, k)
    assert total == 2 * 7 and correct == total


def test_the_link_that_continues_its_track_wins_a_contest():
    t, k, xyz = _two_parallel_particles()
    n = len(t)
    truth = np.arange(n).reshape(-1, 2)                  # truth[f, k]: row of particle k at frame f
    forward_tracks = np.r_[truth[:4, 0], truth[4:, 1]], np.r_[truth[:4, 1], truth[4:, 0]]   # swapped at 3 -> 4
    backward_tracks = truth[:, 0], truth[:, 1]

    def links(tracks):
        track_id = np.concatenate([np.full(len(rows), i) for i, rows in enumerate(tracks)])
        rows = np.concatenate(tracks)
        return pass_links(RawTracks(track_id, t[rows], xyz[rows], rows))

    forward, backward = links(forward_tracks), links(backward_tracks)
    cost = link_costs(t, xyz, forward, 1.0)      # z = 0: weighted and plain positions are the same
    swapped = (forward.earlier == truth[3, 0]) & (forward.later == truth[4, 1])
    assert np.allclose(cost[swapped], 0.3)              # its own history predicts the other particle's place
    # the first links: nothing before frame 0 to look into, and the points after continue them exactly
    first = t[forward.earlier] == 0
    assert np.isnan(cost[first, 0]).all() and np.allclose(cost[first, 1], 0.0)
    earlier, later = reconcile(t, xyz, [forward, backward], 0.05, 1.0)
    assert len(earlier) == 2 * 7 and (k[earlier] == k[later]).all()
    # the threshold drops a single-pass link that no history supports, never an agreed one
    lone = PassLinks(np.array([truth[3, 0]]), np.array([truth[4, 1]]), np.full((1, 2), -1), np.full((1, 2), -1))
    kept, _ = reconcile(t, xyz, [backward, lone], 0.05, 1.0, single_pass_cost_medians=4.0)
    assert truth[3, 0] in kept and len(kept) == len(backward.earlier)


def test_optimal_assignment_finds_the_lower_total_cost_where_greedy_does_not():
    # a -> x is the cheapest pair, but taking it leaves b only y: greedy 1 + 3 = 4, optimal a -> y, b -> x: 2 + 1.5
    rows, cols, cost = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1]), np.array([1.0, 2.0, 1.5, 3.0])
    greedy, optimal = greedy_one_to_one(rows, cols, cost), optimal_one_to_one(rows, cols, cost, 5.0)
    assert greedy.tolist() == [0, 3] and optimal.tolist() == [1, 2]
    assert cost[optimal].sum() < cost[greedy].sum()
    # a pair dearer than leaving its ends unmatched is not made: at bound 1.8 only a -> x and b -> x are worth it
    assert optimal_one_to_one(rows, cols, cost, 1.8).tolist() == [0]
    # against brute force over every one-to-one subset of small seeded random graphs
    rng = np.random.default_rng(5)
    for _ in range(60):
        k = int(rng.integers(1, 9))
        rows, cols, cost, bound = rng.integers(0, 4, k), rng.integers(0, 4, k), rng.random(k) * 2, 1.0 + rng.random()
        best = 0.0
        for subset in range(1 << k):
            s = [q for q in range(k) if subset >> q & 1]
            if len(set(rows[s])) == len(s) == len(set(cols[s])):
                best = max(best, float((bound - cost[s]).sum()))
        got = optimal_one_to_one(rows, cols, cost, bound)
        assert len(set(rows[got])) == len(got) == len(set(cols[got]))
        assert np.isclose((bound - cost[got]).sum(), best)


def test_optimal_reconciliation_keeps_agreed_links_and_fixes_the_contest():
    t, k, xyz = _two_parallel_particles()
    truth = np.arange(len(t)).reshape(-1, 2)
    tracks = [np.r_[truth[:4, 0], truth[4:, 1]], np.r_[truth[:4, 1], truth[4:, 0]]], [truth[:, 0], truth[:, 1]]

    def links(tracks):
        track_id = np.concatenate([np.full(len(rows), i) for i, rows in enumerate(tracks)])
        rows = np.concatenate(tracks)
        return pass_links(RawTracks(track_id, t[rows], xyz[rows], rows))

    earlier, later = reconcile(t, xyz, [links(p) for p in tracks], 0.05, 1.0, 4.0, assignment="optimal")
    assert len(earlier) == 2 * 7 and (k[earlier] == k[later]).all()
    assert len(set(earlier.tolist())) == len(earlier) and len(set(later.tolist())) == len(later)


def test_chosen_chains_give_the_context_where_they_continue_a_candidate():
    # chains 0 -> 1 -> 2 -> 3 and 10 -> 11; candidate 2 -> 3 carried a wrong context (7, 8) before it
    links = PassLinks(np.array([2, 11]), np.array([3, 12]), np.array([[7, 8], [10, -1]]), np.array([[4, -1],
                                                                                                 [-1, -1]]))
    out = with_chain_context(links, np.array([0, 1, 2, 10]), np.array([1, 2, 3, 11]), 13)
    assert out.before.tolist() == [[1, 0], [10, -1]]
    assert out.after.tolist() == [[4, -1], [-1, -1]]        # 3 and 12 continue on no chain: the pass's own


def test_forward_pass_alone_is_track_table():
    t, _, xyz = _two_parallel_particles()
    one = multiframe_track_table(t, xyz, multiframe=MultiFrameConfig(passes="forward"))
    ref = track_table(t, xyz)
    for a, b in zip((one.track_id, one.frame, one.xyz_mm, one.detection), (ref.track_id, ref.frame, ref.xyz_mm,
                                                                          ref.detection)):
        assert np.array_equal(a, b)


def test_bad_multiframe_settings_are_refused():
    with pytest.raises(ValueError):
        MultiFrameConfig(passes="sideways")
    with pytest.raises(ValueError):
        MultiFrameConfig(lookahead_radius_mm=0.0)
    with pytest.raises(ValueError):
        MultiFrameConfig(assignment="best")


def test_two_passes_link_more_and_more_correctly_than_one_on_a_dense_fast_flow():
    # turbulence-like flow, 1500 particles (spacing ~5.2 mm, up to 2 mm/frame): the forward pass
    # alone misses starts and takes wrong candidates where a detection is missed
    volume = np.array([[-30.0, 30.0], [-30.0, 30.0], [-30.0, 30.0]])
    obs = observe(TurbulenceLikeFlow(volume, n_particles=1500, seed=3), 12, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        one = track_table(obs.frame, obs.measured_xyz_mm)
        two = multiframe_track_table(obs.frame, obs.measured_xyz_mm)
    correct_one, total_one = _correct_links(one, obs.particle_id)
    correct_two, total_two = _correct_links(two, obs.particle_id)
    assert correct_two > correct_one * 1.01
    assert correct_two / total_two > correct_one / total_one
    assert correct_two / total_two >= 0.99


def test_track_cli_selects_the_passes(tmp_path, capsys):
    from plen_track.track_cli import main
    from plen_track.tracks_io import read_tracks_csv

    t, k, xyz = _two_parallel_particles(n_frames=10, gap_mm=2.0)
    particles = tmp_path / "particles.csv"
    particles.write_text("frame,x_mm,y_mm,z_mm\n" + "".join(f"{f},{x},{y},{z}\n" for f, (x, y, z) in zip(t, xyz)))
    for passes in ("forward", "forward_backward"):
        out = tmp_path / f"{passes}.csv"
        assert main([str(particles), "-o", str(out), "--passes", passes]) == 0
        assert f"({passes}," in capsys.readouterr().err
        tracks = read_tracks_csv(out)
        assert len(np.unique(tracks.track_id)) == 2 and len(tracks) == 20
    assert main([str(particles), "-o", str(tmp_path / "x.csv"), "--passes", "sideways"]) == 2
    assert "passes" in capsys.readouterr().err
