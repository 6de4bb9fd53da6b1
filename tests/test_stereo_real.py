"""match_stereo on a real pair with ground truth: Middlebury 2014 "motorcycle" (as
scikit-image ships it), against stock OpenCV SGBM in the same run (issue 15: density >= 0.85,
bad-1, bad-2 and the median error no worse than stock's)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

pytest.importorskip("skimage", reason="scikit-image ships the Middlebury pair (test extra)")

from benchmarks.bench_stereo import (  # noqa: E402
    REAL_BLOCK,
    REAL_NUM_DISPARITIES,
    REAL_TARGET_DENSITY,
    disparity_scores,
    real_pair,
    stock_sgbm,
)
from diagram.systems.stereo_match import estimate_noise_sigma, match_stereo  # noqa: E402

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def pair():
    return real_pair()


@pytest.fixture(scope="module")
def scores(pair):
    left, right, truth = pair
    kw = {"min_disparity": 0, "block_size": REAL_BLOCK}
    out = {
        "stock": disparity_scores(stock_sgbm(left, right, REAL_NUM_DISPARITIES), truth),
        "ours": disparity_scores(match_stereo(left, right, REAL_NUM_DISPARITIES, **kw), truth),
        "texture only": disparity_scores(match_stereo(left, right, REAL_NUM_DISPARITIES,
                                                      refine_iterations=0, **kw), truth),
    }
    for name, s in out.items():
        print(f"{name:13s}", {k: round(v, 4) for k, v in s.items()})
    return out


def test_ground_truth_is_disparity_in_pixels_with_nan_where_unknown(pair):
    left, right, truth = pair
    assert left.shape == right.shape == (*truth.shape, 3)
    known = np.isfinite(truth)
    assert 0.9 < known.mean() < 0.95
    assert 5 < np.nanmin(truth) and np.nanmax(truth) < REAL_NUM_DISPARITIES


def test_the_noise_relative_texture_stage_keeps_the_density_and_does_no_harm(scores):
    stock, tex = scores["stock"], scores["texture only"]
    assert tex["density"] >= REAL_TARGET_DENSITY
    assert tex["bad-1"] <= stock["bad-1"]
    assert tex["bad-2"] <= stock["bad-2"]
    assert tex["median"] <= stock["median"]


def test_ours_keeps_the_density_and_bad_2_of_stock_sgbm(scores):
    stock, ours = scores["stock"], scores["ours"]
    assert ours["density"] >= REAL_TARGET_DENSITY
    assert ours["bad-2"] <= stock["bad-2"]


def test_ours_does_no_harm_against_stock_sgbm_on_the_motorcycle(scores):
    """Issue 15's targets, all in one run: the gated sub-pixel refinement included."""
    stock, ours = scores["stock"], scores["ours"]
    assert ours["density"] >= REAL_TARGET_DENSITY
    assert ours["bad-1"] <= stock["bad-1"]
    assert ours["bad-2"] <= stock["bad-2"]
    assert ours["median"] <= stock["median"]


def test_the_gated_refinement_keeps_the_texture_stage_errors(scores):
    """Where the refinement acts it must not add gross errors: bad-1 within 0.2 points of the
    texture stage alone (7.00%; ungated it was 20.4%)."""
    assert scores["ours"]["bad-1"] <= scores["texture only"]["bad-1"] + 0.002
    assert scores["ours"]["median"] <= scores["texture only"]["median"]


def test_noise_estimate_follows_added_noise_not_texture(pair):
    grey = cv2.cvtColor(pair[0], cv2.COLOR_RGB2GRAY)
    base = estimate_noise_sigma(grey)
    rng = np.random.default_rng(0)
    noisy = np.clip(grey + rng.normal(0, 3.0, grey.shape), 0, 255).astype(np.uint8)
    estimate = estimate_noise_sigma(noisy)
    assert base < 1.5
    assert np.hypot(base, 3.0) * 0.8 < estimate < np.hypot(base, 3.0) * 1.2
