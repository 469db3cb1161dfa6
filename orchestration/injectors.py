"""Manipulators that act on the signals between plant and controller: noise and disturbances.

Each injector is a small deterministic object keyed by the integer step index k, so a run is
reproducible from the scenario and its seed alone, whichever link carries the commands.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["NoNoise", "BandLimitedWhiteNoise", "GaussianNoise", "make_noise", "DisturbanceStep"]

_BLOCK = 4096   # samples drawn at once: one numpy call per block, not one per step


class NoNoise:
    """Perfect measurement (case C1)."""

    def apply(self, k: int, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        return q


class _HeldGaussianNoise:
    """Zero-mean Gaussian samples with per-channel std, each held for ``hold`` steps.

    One PCG64 stream per scenario seed; the samples for channel c at hold-interval j are
    ``normal[j, c] * std[c]``, drawn in blocks of 4096 intervals, so the sequence depends only
    on the seed (not on how far a run got or how it was stepped).
    """

    def __init__(self, std: list[float], hold: int, seed: int) -> None:
        if hold < 1:
            raise ValueError(f"noise hold: got {hold}, expected >= 1 step")
        self.std = np.asarray(std, dtype=float)
        self.hold = hold
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._block_index = -1
        self._block: list[tuple[float, float, float, float]] = []
        self._block_array = np.empty((0, 4))   # the same samples as an array (samples())
        self._block_start = 0   # first hold-interval j of _block (apply's fast path)

    def sample(self, k: int) -> tuple[float, float, float, float]:
        j = k // self.hold
        block_index, offset = divmod(j, _BLOCK)
        if block_index != self._block_index:
            if block_index < self._block_index:
                raise ValueError(f"noise: step {k} is behind the stream; noise is drawn forward only")
            while self._block_index < block_index:
                draws = self._rng.standard_normal((_BLOCK, 4))
                self._block_index += 1
            self._block_array = draws * self.std
            self._block = [tuple(row) for row in self._block_array.tolist()]
            self._block_start = block_index * _BLOCK
        return self._block[offset]

    def samples(self, k0: int, n: int) -> np.ndarray:
        """The samples of steps k0 … k0 + n − 1 as an (n, 4) array: :meth:`sample` of each, at once."""
        intervals = np.arange(k0, k0 + n) // self.hold
        out = np.empty((n, 4))
        for block_index in range(int(intervals[0]) // _BLOCK, int(intervals[-1]) // _BLOCK + 1):
            first = block_index * _BLOCK
            self.sample(first * self.hold if first * self.hold >= k0 else k0)   # block_index is now the current block
            inside = (intervals >= first) & (intervals < first + _BLOCK)
            out[inside] = self._block_array[intervals[inside] - first]
        return out

    def apply(self, k: int, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        offset = k // self.hold - self._block_start
        # inside the current block (every step but one in 4096): index it, skip sample()'s call
        n = self._block[offset] if 0 <= offset < len(self._block) else self.sample(k)
        return (q[0] + n[0], q[1] + n[1], q[2] + n[2], q[3] + n[3])


class BandLimitedWhiteNoise(_HeldGaussianNoise):
    """Simulink's Band-Limited White Noise block (spec §7).

    One Gaussian sample per sample time Ts with variance P / Ts, held for Ts:
    σ = sqrt(P / Ts) per channel (≈ 0.316 for the paper's P = 1e-4, Ts = 1 ms).
    """

    def __init__(self, power: list[float], sample_time: float, step: float, seed: int) -> None:
        hold = int(round(sample_time / step))
        super().__init__([math.sqrt(p / sample_time) for p in power], hold, seed)
        self.power = list(power)
        self.sample_time = sample_time


class GaussianNoise(_HeldGaussianNoise):
    """White Gaussian noise with a given standard deviation per channel, a new sample every step."""

    def __init__(self, std: list[float], seed: int) -> None:
        super().__init__(std, 1, seed)


def make_noise(noise: dict, step: float, seed: int):
    """The injector for a scenario's validated ``[noise]`` table."""
    kind = noise["kind"]
    if kind == "band_limited":
        return BandLimitedWhiteNoise(noise["power"], noise["sample_time"], step, seed)
    if kind == "gaussian":
        return GaussianNoise(noise["std"], seed)
    return NoNoise()


class DisturbanceStep:
    """A step added to the plant's disturbance (its ``d_ext`` inputs) from step index ``k_on`` on."""

    def __init__(self, k_on: int, value: tuple[float, float, float, float]) -> None:
        self.k_on = k_on
        self.value = tuple(float(v) for v in value)

    def d_ext(self, k: int) -> tuple[float, float, float, float] | None:
        """The external disturbance for step k, or None when unchanged from the previous step."""
        if k == self.k_on:
            return self.value
        return None


class SampledDisturbance:
    """The disturbance profile (plus any step) fed through a plant's ``d_ext`` inputs.

    For a plant that does not evaluate the profile itself (every plant but the built-in
    ``wmr``, which integrates it at each RK4 stage): d_i(t_k) = bias + amp sin(ω t_k + phase),
    the profile of ``Scenario.disturbance_profiles``, sampled at t_k = k·h and held over the
    step, plus the step value from ``k_on`` on.
    """

    def __init__(self, profiles: dict[str, dict[str, float]], h: float,
                 step: tuple[int, tuple[float, float, float, float]] | None = None) -> None:
        self.h = h
        self.profiles = [profiles[f"d{i}"] for i in range(1, 5)]
        self.k_on, self.step_value = step if step is not None else (None, (0.0, 0.0, 0.0, 0.0))

    def d_ext(self, k: int) -> tuple[float, float, float, float]:
        """The external disturbance held over step k (the plant sends it only when it changed)."""
        t = k * self.h
        on = self.k_on is not None and k >= self.k_on
        return tuple(p["bias"] + p["amp"] * math.sin(p["omega"] * t + p["phase"]) + (s if on else 0.0)
                     for p, s in zip(self.profiles, self.step_value))
