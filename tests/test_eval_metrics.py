"""The paper's particle metrics on examples small enough to compute by hand."""

import math

import numpy as np
import pytest
import torch

from liphys.errors import ConfigError
from liphys.eval import mean_nearest_distance, nearest_distance, one_to_one_distance


def test_one_to_one_by_hand():
    true = np.array([[0.0, 0, 0], [1, 0, 0]])
    pred = np.array([[3.0, 4, 0], [1, 0, 1]])  # distances 5 and 1
    assert one_to_one_distance(pred, true) == pytest.approx(3.0)
    assert one_to_one_distance(torch.tensor(true), torch.tensor(true)) == 0.0


def test_nearest_is_from_each_true_particle_and_ignores_order():
    true = np.array([[0.0, 0, 0], [10, 0, 0]])
    pred = np.array([[10.0, 0, 2], [0, 1, 0], [0, 0.5, 0]])  # nearest: 0.5 and 2
    assert nearest_distance(pred, true) == pytest.approx(1.25)
    assert nearest_distance(pred[::-1], true) == pytest.approx(1.25)
    # Not symmetric: from the predictions' side the far one (0, 1, 0) counts too.
    assert nearest_distance(true, pred) == pytest.approx((2 + 1 + 0.5) / 3)
    # One-to-one would punish a permutation; the nearest distance does not.
    assert nearest_distance(true[::-1], true) == 0.0
    assert one_to_one_distance(true[::-1], true) == pytest.approx(10.0)


def test_mean_over_frames():
    true = np.zeros((2, 1, 3))
    pred = np.array([[[0.0, 0, 1]], [[0.0, 3, 0]]])
    assert mean_nearest_distance(pred, true) == pytest.approx(2.0)


def test_bad_shapes():
    with pytest.raises(ConfigError, match="same N"):
        one_to_one_distance(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(ConfigError, match="non-empty"):
        nearest_distance(np.zeros((0, 3)), np.zeros((4, 3)))
    with pytest.raises(ConfigError, match="same T"):
        mean_nearest_distance(np.zeros((2, 3, 3)), np.zeros((3, 3, 3)))


def test_spearman_ties_readings_that_differ_by_float_noise():
    """A learned fluid's constant reading (0.371 at every ν, up to float noise) has no
    order: argsort's ranks of the noise gave it a Spearman of 0.94 (issue 24)."""
    from liphys.eval.response import RESPONSE_VISCOSITIES, _ranked, spearman

    noisy = [0.3710001, 0.3710004, 0.3710002, 0.3710006, 0.3710005, 0.3710007]
    assert math.isnan(spearman(noisy, RESPONSE_VISCOSITIES))
    assert _ranked(spearman(noisy, RESPONSE_VISCOSITIES)) == 0.0
    assert spearman([0.01, 0.02, 0.06, 0.1, 0.2, 0.3], RESPONSE_VISCOSITIES) == 1.0
    # one neighbouring pair swapped
    assert abs(spearman([0.02, 0.01, 0.05, 0.1, 0.2, 0.4], RESPONSE_VISCOSITIES) - 0.943) < 1e-3
    # noise about a value whose log10 sits on a rounding edge ties too (a gap, not a bin)
    edge = 10**-0.4305
    jitter = [edge * (1 + 1e-7 * k) for k in (3, -2, 1, -1, 2, 0)]
    assert math.isnan(spearman(jitter, RESPONSE_VISCOSITIES))
    # two values that tie share their rank
    tied = spearman([0.01, 0.05, 0.05, 0.1, 0.2, 0.4], RESPONSE_VISCOSITIES)
    assert 0.94 < tied < 1.0
