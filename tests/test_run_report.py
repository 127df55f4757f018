"""The run report scores particles, links and velocities against ground truth (noisy truth as input)."""
import numpy as np

from plen_driver.synth.flows import make_flow
from plen_locate.presets import get_preset
from plen_track.report import FrameParticles, analyse, summary_lines, write_figures

RNG = np.random.default_rng(5)


def flow_truth(n_frames=30, n_particles=150):
    flow = make_flow("vortex_ring", get_preset("macro_f2.4").volume_mm, n_particles=n_particles, seed=2,
                     n_frames=n_frames)
    columns = {k: [] for k in ("stamp_ns", "particle_id", "x_mm", "y_mm", "z_mm",
                               "u_mm_per_frame", "v_mm_per_frame", "w_mm_per_frame")}
    for f in range(n_frames):
        ids, xyz = flow.positions(f)
        vid, velocity = flow.velocity(f)
        assert np.array_equal(ids, vid)
        columns["stamp_ns"].append(np.full(len(ids), f * 33_333_333))
        columns["particle_id"].append(ids)
        for k, name in enumerate("xyz"):
            columns[f"{name}_mm"].append(xyz[:, k])
        for k, name in enumerate("uvw"):
            columns[f"{name}_mm_per_frame"].append(velocity[:, k])
    return {k: np.concatenate(v) for k, v in columns.items()}


def test_noisy_truth_scores_as_expected_and_smoothing_helps(tmp_path):
    truth = flow_truth()
    xyz = np.stack([truth["x_mm"], truth["y_mm"], truth["z_mm"]], 1)
    keep = RNG.uniform(size=len(xyz)) > 0.05                      # 5 % missed
    noise = np.c_[RNG.normal(0, 0.01, (len(xyz), 2)), RNG.normal(0, 0.2, len(xyz))]
    detected = (xyz + noise)[keep]
    stamps = truth["stamp_ns"][keep]
    frames = sorted(set(stamps.tolist()))
    particles = FrameParticles.from_frames(frames, [detected[stamps == s] for s in frames])
    results = analyse(particles, truth)
    assert 0.93 < results.location.located_fraction < 0.97
    assert results.location.ghost_fraction < 0.01
    hw = results.location.half_width_95_mm()
    assert hw[0] < 0.03 and 0.25 < hw[2] < 0.5
    assert results.correct_link_fraction > 0.97
    raw, smooth = results.velocity_95_raw_mm_per_frame, results.velocity_95_smoothed_mm_per_frame
    assert np.all(smooth < raw) and smooth[2] < raw[2] / 3
    text = "\n".join(summary_lines(results))
    assert "located" in text and "correct links" in text
    paths = write_figures(results, tmp_path, fps=30.0, label="test")
    assert all(p.exists() and p.stat().st_size > 10_000 for p in paths)
