"""The synthetic sensor's shot noise: Poisson counts, from their normal approximation where that is exact enough."""
import numpy as np
import pytest

from plen_driver.synth.render import GAUSSIAN_SHOT_NOISE_MAX_SKEWNESS, shot_noise_e


@pytest.mark.parametrize("lam", [0.0, 3.0, 20.0, 340.0, 5000.0])
def test_counts_have_the_poisson_mean_and_variance(lam):
    counts = shot_noise_e(np.full(400_000, lam), 13.0, np.random.default_rng(1))
    assert counts.dtype == np.float32
    assert counts.mean() == pytest.approx(lam, abs=4 * np.sqrt(lam / counts.size) + 1e-9)
    assert counts.var() == pytest.approx(lam, rel=0.02, abs=1e-9)


def test_with_the_read_noise_the_sum_is_gaussian_to_the_stated_skewness():
    """Poisson + 13 e- read noise against its Gaussian draw: same skewness to within sampling noise."""
    rng = np.random.default_rng(2)
    lam, read = 340.0, 13.0  # where the sum's skewness is largest (0.03)
    n = 1_000_000
    fast = shot_noise_e(np.full(n, lam), read, rng) + read * rng.standard_normal(n)
    exact = rng.poisson(lam, n) + read * rng.standard_normal(n)

    def skewness(x):
        return float(np.mean((x - x.mean()) ** 3) / x.std() ** 3)

    assert skewness(exact) == pytest.approx(lam / (lam + read**2) ** 1.5, abs=0.01)
    assert abs(skewness(fast)) < 0.01 and lam / (lam + read**2) ** 1.5 < GAUSSIAN_SHOT_NOISE_MAX_SKEWNESS
    assert np.mean(fast) == pytest.approx(np.mean(exact), abs=0.1)
    assert np.var(fast) == pytest.approx(np.var(exact), rel=0.01)


def test_without_read_noise_low_counts_are_exact_poisson():
    rng = np.random.default_rng(3)
    lam = np.array([0.0, 0.3, 4.0, 50.0] * 50_000)
    counts = shot_noise_e(lam, 0.0, rng)
    low = lam / np.maximum(lam, 1e-12) ** 1.5 > GAUSSIAN_SHOT_NOISE_MAX_SKEWNESS
    assert np.array_equal(counts[low], np.round(counts[low])) and counts[low].min() >= 0  # whole counts
    assert np.all(counts[lam == 0] == 0)
    for value in (0.3, 4.0, 50.0):
        assert counts[lam == value].mean() == pytest.approx(value, rel=0.05)
        assert counts[lam == value].var() == pytest.approx(value, rel=0.05)
