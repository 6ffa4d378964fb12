"""bench.calibration_transfer's coverage: a scale fitted at a level on some windows holds that level on windows
exchangeable with them, per future frame, with every window or every person alike."""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration_transfer import coverage


@pytest.mark.parametrize("level", [0.9, 0.99])
@pytest.mark.parametrize("by_person", [False, True])
def test_a_level_fitted_on_some_windows_holds_on_windows_like_them(level, by_person):
    rng = np.random.default_rng(0)
    w, f, j = 4000, 3, 5
    score = rng.gamma(2.0, 1.0, (w, f, j)) * np.array([1.0, 2.0, 3.0])[None, :, None]  # each frame its own scale
    people = rng.integers(0, 8, w).astype(str)
    fit = np.arange(w) % 2 == 0
    got = coverage(score, fit, ~fit, people if by_person else None, level=level)
    assert got.shape == (f,)
    np.testing.assert_allclose(got, level, atol=0.01 if level == 0.9 else 0.004)
    if level > 0.9:
        assert (got > coverage(score, fit, ~fit, people if by_person else None, level=0.9) + 0.05).all()
