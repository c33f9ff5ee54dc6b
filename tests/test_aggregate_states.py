"""Light-state smoothing: the HMM keeps real changes and corrects one-frame flickers."""

import numpy as np
import pytest

from te_label.runs.aggregate.states import GREEN, RED, UNKNOWN, YELLOW, LightHMM


def _times(n, dt_s=0.5):
    return [k * dt_s for k in range(n)]


def test_a_red_to_green_switch_stays_switched():
    obs = [RED] * 8 + [GREEN] * 8
    assert LightHMM().viterbi(obs, _times(len(obs))) == obs


def test_a_switch_confirmed_by_two_frames_is_kept():
    obs = [RED] * 8 + [GREEN] * 2
    assert LightHMM().viterbi(obs, _times(len(obs))) == obs


@pytest.mark.parametrize(
    "run, flicker", [(RED, GREEN), (RED, YELLOW), (GREEN, RED), (GREEN, YELLOW), (RED, UNKNOWN), (GREEN, UNKNOWN)]
)
def test_a_single_frame_flicker_inside_a_constant_run_is_corrected(run, flicker):
    obs = [run] * 6 + [flicker] + [run] * 6
    path = LightHMM().viterbi(obs, _times(len(obs)))
    assert path == [run] * len(obs), (run, flicker, path)


def test_the_signal_cycle_green_yellow_red_is_kept():
    obs = [GREEN] * 6 + [YELLOW] * 3 + [RED] * 6
    assert LightHMM().viterbi(obs, _times(len(obs))) == obs


def test_a_long_gap_makes_a_change_cheap():
    # after 60 s without observation a single differing frame at the end is believable
    hmm = LightHMM()
    obs = [RED] * 6 + [GREEN]
    near = hmm.viterbi(obs, _times(7))
    far = hmm.viterbi(obs, _times(6) + [2.5 + 60.0])
    assert near[-1] == RED and far[-1] == GREEN


def test_transition_matrices_are_stochastic_and_plausible():
    hmm = LightHMM()
    a = hmm.transition_matrix(0.5)
    assert np.allclose(a.sum(axis=1), 1.0) and np.all(a > 0)
    assert a[RED, GREEN] > 10 * a[RED, YELLOW]  # the cycle is red -> green -> yellow -> red
    assert a[GREEN, YELLOW] > 5 * a[GREEN, RED]
    assert a[YELLOW, RED] > 50 * a[YELLOW, GREEN]
    assert np.allclose(hmm.transition_matrix(0.0), np.eye(4))
    e = hmm.emission_matrix()
    assert np.allclose(e.sum(axis=1), 1.0) and np.all(np.diag(e) == e.max(axis=1))


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="class ids 0..3"):
        LightHMM().viterbi([1, 5], [0.0, 0.5])
    with pytest.raises(ValueError, match="2 observations but 1 times"):
        LightHMM().viterbi([1, 1], [0.0])
    assert LightHMM().viterbi([], []) == []
