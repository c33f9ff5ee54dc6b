"""Light states over time: a hidden Markov model over unknown / red / green / yellow, decoded by Viterbi.

Hidden states and observations use the light class ids (0 unknown, 1 red, 2 green, 3 yellow).
The transition matrix between two observations ``dt`` seconds apart (rounded to 1 ms) is ``expm(Q dt)`` of a rate
matrix ``Q`` (per second), so frames at 2 Hz, 10 Hz or with gaps are handled alike:

- the signal cycle: green -> yellow and red -> green at 1/25 s (phases of about 25 s), yellow -> red
  at 1/3 s (yellow lasts about 3 s);
- implausible jumps (green -> red, yellow -> green, red -> yellow) at 1/2000 s;
- any colour -> unknown at 1/300 s, unknown -> each colour at 1/100 s.

Emissions ``P(observed | true)``: a colour is seen as itself with 0.85, as ``unknown`` with 0.08
and as each other colour with 0.035; a true ``unknown`` is seen as unknown with 0.85 and as each
colour with 0.05. The prior is uniform. With these numbers a one-frame flicker inside a constant
run is overruled (keeping it costs an implausible jump or two cycle transitions), while a change
that the following two frames confirm is kept. ``transition_matrix(0.5)`` prints the 2 Hz matrix
(it is in docs/aggregation.md).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import numpy as np

UNKNOWN, RED, GREEN, YELLOW = 0, 1, 2, 3
STATE_NAMES = ("unknown", "red", "green", "yellow")
NUM_STATES = 4


@dataclass(frozen=True)
class LightHMM:
    cycle_rate_per_s: float = 1.0 / 25.0  # green -> yellow, red -> green
    yellow_to_red_rate_per_s: float = 1.0 / 3.0
    implausible_rate_per_s: float = 1.0 / 2000.0  # green -> red, yellow -> green, red -> yellow
    to_unknown_rate_per_s: float = 1.0 / 300.0
    from_unknown_rate_per_s: float = 1.0 / 100.0  # unknown -> each colour
    p_correct: float = 0.85  # a colour seen as itself
    p_seen_unknown: float = 0.08  # a colour seen as unknown
    p_unknown_as_colour: float = 0.05  # a true unknown seen as a given colour

    def rate_matrix(self) -> np.ndarray:
        q = np.zeros((NUM_STATES, NUM_STATES))
        c, imp = self.cycle_rate_per_s, self.implausible_rate_per_s
        q[GREEN, YELLOW] = c
        q[RED, GREEN] = c
        q[YELLOW, RED] = self.yellow_to_red_rate_per_s
        q[GREEN, RED] = q[YELLOW, GREEN] = q[RED, YELLOW] = imp
        for s in (RED, GREEN, YELLOW):
            q[s, UNKNOWN] = self.to_unknown_rate_per_s
            q[UNKNOWN, s] = self.from_unknown_rate_per_s
        np.fill_diagonal(q, -q.sum(axis=1))
        return q

    def transition_matrix(self, dt_s: float) -> np.ndarray:
        """``A[i, j] = P(state j at t + dt | state i at t)`` (a copy)."""
        return _transition(self, int(round(1000.0 * max(float(dt_s), 0.0)))).copy()

    def emission_matrix(self) -> np.ndarray:
        """``E[i, k] = P(observed k | true i)``."""
        e = np.zeros((NUM_STATES, NUM_STATES))
        other = (1.0 - self.p_correct - self.p_seen_unknown) / 2.0
        for s in (RED, GREEN, YELLOW):
            e[s, :] = other
            e[s, s] = self.p_correct
            e[s, UNKNOWN] = self.p_seen_unknown
        e[UNKNOWN, :] = self.p_unknown_as_colour
        e[UNKNOWN, UNKNOWN] = 1.0 - 3 * self.p_unknown_as_colour
        return e

    def viterbi(self, observed: Sequence[int], times_s: Sequence[float]) -> list[int]:
        """The most likely state sequence for observed class ids (0-3) at ``times_s`` (non-decreasing)."""
        obs = [int(o) for o in observed]
        if not obs:
            return []
        bad = [o for o in obs if not 0 <= o < NUM_STATES]
        if bad:
            raise ValueError(f"light states must be class ids 0..3, got {bad}")
        if len(times_s) != len(obs):
            raise ValueError(f"{len(obs)} observations but {len(times_s)} times")
        log_e = np.log(self.emission_matrix())
        score = np.log(np.full(NUM_STATES, 1.0 / NUM_STATES)) + log_e[:, obs[0]]
        back = np.zeros((len(obs), NUM_STATES), dtype=np.int64)
        for k in range(1, len(obs)):
            dt_ms = int(round(1000.0 * max(float(times_s[k]) - float(times_s[k - 1]), 0.0)))
            cand = score[:, None] + _log_transition(self, dt_ms)  # from i to j
            back[k] = np.argmax(cand, axis=0)
            score = cand[back[k], np.arange(NUM_STATES)] + log_e[:, obs[k]]
        path = [int(np.argmax(score))]
        for k in range(len(obs) - 1, 0, -1):
            path.append(int(back[k, path[-1]]))
        return path[::-1]


def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (small, well-scaled matrices)."""
    norm = float(np.abs(m).sum(axis=1).max())
    squarings = max(0, int(np.ceil(np.log2(norm))) + 1) if norm > 0.5 else 0
    a = m / 2.0**squarings
    out = term = np.eye(len(m))
    for k in range(1, 18):
        term = term @ a / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


@functools.lru_cache(maxsize=4096)
def _transition(hmm: LightHMM, dt_ms: int) -> np.ndarray:
    a = np.clip(_expm(hmm.rate_matrix() * (dt_ms / 1000.0)), 1e-12, None)
    a = a / a.sum(axis=1, keepdims=True)
    a.setflags(write=False)
    return a


@functools.lru_cache(maxsize=4096)
def _log_transition(hmm: LightHMM, dt_ms: int) -> np.ndarray:
    out = np.log(_transition(hmm, dt_ms))
    out.setflags(write=False)
    return out


__all__ = ["LightHMM", "STATE_NAMES", "UNKNOWN", "RED", "GREEN", "YELLOW"]
