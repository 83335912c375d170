"""The accelerometer and ADC chain of the simulated vehicle.

    true acceleration a(t) [m/s^2]
      + sensor noise  (white, one-sided density N [m/s^2/sqrt(Hz)])
      + offset + drift (constant, linear in time, random walk)
      -> optional high-pass (Butterworth, order m, corner f_hp: an IEPE/piezo sensor
         does not pass DC, so offset and drift are removed and the lowest frequencies cut)
      -> anti-alias low-pass (Butterworth, order n, cut-off f_c)
      -> ADC: range +-R, b bits: LSB q = 2R / 2^b, counts = round(x / q),
         clipped to [-2^(b-1), 2^(b-1) - 1]  -> int16 counts, scale q [m/s^2 per count]

`SensorModel.process(accel)` is streaming: call it on consecutive chunks; the
filter state, the drift and the random generators carry over, so the result does
not depend on the chunk size (checked in tests). Channels get independent noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from sim.scenario import AcquisitionConfig


def white_noise_sigma(noise_density_mps2_per_rthz: float, sample_rate_hz: float) -> float:
    """Per-sample standard deviation of white noise of one-sided density N sampled at f_s.

    A one-sided PSD N^2 flat from 0 to f_s/2 has variance sigma^2 = N^2 f_s / 2.
    """
    return float(noise_density_mps2_per_rthz) * np.sqrt(float(sample_rate_hz) / 2.0)


def adc_lsb_mps2(range_mps2: float, bits: int) -> float:
    """ADC step q = 2 R / 2^b [m/s^2 per count] for a +-R full scale and b bits."""
    return 2.0 * float(range_mps2) / float(2**bits)


@dataclass(frozen=True)
class SensorOutput:
    """One processed chunk: counts (n, C) int16, and how many samples clipped per channel."""

    counts: np.ndarray
    clipped: np.ndarray


class SensorModel:
    """Streaming accelerometer + anti-alias filter + ADC model.

    Parameters:
        config: the scenario's AcquisitionConfig (noise density, offset, drift,
            anti-alias cut-off and order, ADC range and bits, channels).
        seed: random seed (noise and random-walk drift).

    Attributes:
        scale_mps2_per_count: the ADC step q [m/s^2 per count] (same for all channels).
        anti_alias_hz: the filter's cut-off [Hz] (0.4 f_s unless configured), or None
            when anti_alias_order is 0 (no filter).
    """

    def __init__(self, config: AcquisitionConfig, seed: int = 0) -> None:
        self.config = config
        self.sample_rate_hz = float(config.sample_rate_hz)
        self.n_channels = config.n_channels
        self.scale_mps2_per_count = adc_lsb_mps2(config.adc_range_mps2, config.adc_bits)
        self._lo = -(2 ** (config.adc_bits - 1))
        self._hi = 2 ** (config.adc_bits - 1) - 1
        # two generators, so that the draws do not depend on how the stream is chunked
        self._rng = np.random.default_rng([int(seed), 0x5E5])
        self._rng_walk = np.random.default_rng([int(seed), 0xD81F7])
        self._sigma = white_noise_sigma(config.noise_density_mps2_per_rthz, self.sample_rate_hz)
        # random walk: increment std per sample = D * sqrt(dt)
        self._walk_step = config.drift_random_walk_mps2_per_rts * np.sqrt(1.0 / self.sample_rate_hz)
        self._walk = np.zeros(self.n_channels)
        self._n_done = 0
        self._hp = None
        self._hp_zi: np.ndarray | None = None
        if config.high_pass_hz is not None:
            self._hp = signal.butter(config.high_pass_order, config.high_pass_hz, btype="high",
                                     fs=self.sample_rate_hz, output="sos")
        if config.anti_alias_order > 0:
            self.anti_alias_hz: float | None = config.anti_alias_hz or 0.4 * self.sample_rate_hz
            self._sos = signal.butter(config.anti_alias_order, self.anti_alias_hz, btype="low",
                                      fs=self.sample_rate_hz, output="sos")
            self._zi: np.ndarray | None = None
        else:
            self.anti_alias_hz = None
            self._sos = None
            self._zi = None

    def process(self, accel_mps2: np.ndarray) -> SensorOutput:
        """Turn the next chunk of true acceleration (n,) or (n, C) [m/s^2] into ADC counts (n, C)."""
        a = np.asarray(accel_mps2, dtype=np.float64)
        if a.ndim == 1:
            a = np.repeat(a[:, None], self.n_channels, axis=1)
        if a.ndim != 2 or a.shape[1] != self.n_channels:
            raise ValueError(f"accel_mps2 must be (n,) or (n, {self.n_channels}), got shape {a.shape}")
        n = a.shape[0]
        cfg = self.config
        t_s = (self._n_done + np.arange(n)) / self.sample_rate_hz
        x = a + (cfg.offset_mps2 + cfg.drift_mps2_per_s * t_s)[:, None]
        if self._sigma > 0:
            x = x + self._rng.standard_normal((n, self.n_channels)) * self._sigma
        if self._walk_step > 0:
            steps = self._rng_walk.standard_normal((n, self.n_channels)) * self._walk_step
            walk = self._walk[None, :] + np.cumsum(steps, axis=0)
            if n:
                self._walk = walk[-1].copy()
            x = x + walk
        if self._hp is not None and n:
            if self._hp_zi is None:
                # start in the steady state of the first value (a sensor that has been on for a while)
                zi0 = signal.sosfilt_zi(self._hp)
                self._hp_zi = zi0[:, :, None] * x[0][None, None, :]
            x, self._hp_zi = signal.sosfilt(self._hp, x, axis=0, zi=self._hp_zi)
        if self._sos is not None and n:
            if self._zi is None:
                # start in the steady state of the first value: no switch-on transient from the offset
                zi0 = signal.sosfilt_zi(self._sos)
                self._zi = zi0[:, :, None] * x[0][None, None, :]
            x, self._zi = signal.sosfilt(self._sos, x, axis=0, zi=self._zi)
        counts = np.rint(x / self.scale_mps2_per_count)
        clipped = np.count_nonzero((counts < self._lo) | (counts > self._hi), axis=0)
        counts = np.clip(counts, self._lo, self._hi).astype(np.int16)
        self._n_done += n
        return SensorOutput(counts, clipped)
