"""
Joint-angle sensor model: sample rate, noise, latency and quantisation, seeded.

The tracker (3D Guidance, 1-DOF experiments) and the data glove (ShapeHand, hand
experiments) both sample the joints at a fixed rate and deliver each sample some time later.
Usage, by whoever owns the clock (the experiments' loop, or the ``plant_sim`` node)::

    if sensor.due(t):
        sensor.sample(t, plant.angles)           # take the sample now (true angles)
    angles, stamp = sensor.reading(t)           # what the device has delivered by t

``stamp`` is the sample time (what goes into ``header.stamp``); ``angles`` is None until the
first sample has been delivered. Arrays may carry a leading batch dimension (one row per
trial); every trial draws its own noise from its own seed.
"""

import math
from typing import Optional, Sequence, Tuple

from agonist_ros.sim.parameters import GLOVE, SensorData, TRACKER
import numpy as np

#: Noise samples drawn at once per trial (an implementation detail: any value gives the same
#: noise sequence).
NOISE_BLOCK = 256


class SensorModel:
    """A sampled, noisy, late, quantised joint-angle sensor."""

    def __init__(self, n_joints: int, rate_hz: float = TRACKER.rate_hz,
                 noise_std: float = TRACKER.noise_std, latency: float = TRACKER.latency,
                 quantisation: float = TRACKER.quantisation, seed: int = 0,
                 seeds: Optional[Sequence[int]] = None):
        """Create the sensor; ``seeds`` (one per trial) makes it a batch sensor."""
        for name, v in (('rate_hz', rate_hz), ('noise_std', noise_std), ('latency', latency),
                        ('quantisation', quantisation)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'SensorModel: {name} = {v!r} must be finite and >= 0')
        if rate_hz <= 0.0:
            raise ValueError('SensorModel: rate_hz must be > 0')
        self.n_joints = int(n_joints)
        self.rate_hz = float(rate_hz)
        self.noise_std = float(noise_std)
        self.latency = float(latency)
        self.quantisation = float(quantisation)
        self.batched = seeds is not None
        seeds = [seed] if seeds is None else list(seeds)
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        # noise drawn NOISE_BLOCK samples at a time per trial: the same numbers as one draw
        # per sample (a Generator's stream does not depend on how it is sliced), with one
        # call per trial and block instead of one per trial and sample
        self._noise = np.zeros((len(self._rngs), 0, self.n_joints))
        self._noise_next = 0
        self.reset()

    @classmethod
    def from_data(cls, data: SensorData, n_joints: int, seed: int = 0,
                  seeds: Optional[Sequence[int]] = None) -> 'SensorModel':
        """Build from a :class:`SensorData` (``parameters.TRACKER`` or ``GLOVE``)."""
        return cls(n_joints, data.rate_hz, data.noise_std, data.latency, data.quantisation,
                   seed, seeds)

    @classmethod
    def for_joints(cls, n_joints: int, seed: int = 0,
                   seeds: Optional[Sequence[int]] = None) -> 'SensorModel':
        """Return the paper's sensor: the tracker for one joint, the glove for a hand."""
        return cls.from_data(TRACKER if n_joints == 1 else GLOVE, n_joints, seed, seeds)

    @property
    def period(self) -> float:
        """Sample period, s."""
        return 1.0 / self.rate_hz

    @property
    def next_sample_time(self) -> float:
        """Time of the next sample, s."""
        return self._k * self.period

    def reset(self) -> None:
        """Forget every sample; the next one is taken at t = 0."""
        self._k = 0
        self._queue = []          # (delivery time, stamp, values), in sample order
        self._value = None
        self._stamp = None

    def due(self, t: float) -> bool:
        """Return True when a sample is due at or before ``t``."""
        return self.next_sample_time <= t + 1e-9

    def sample(self, t: float, true_angles) -> None:
        """Take the sample due now from ``true_angles`` (rad) and schedule its delivery."""
        true = np.array(true_angles, dtype=float)
        shape = (len(self._rngs), self.n_joints) if self.batched else (self.n_joints,)
        if true.shape != shape:
            raise ValueError(f'sample: expected angles of shape {shape}, got {true.shape}')
        if self.noise_std > 0.0:
            noise = self._draw_noise()
            true = true + self.noise_std * (noise if self.batched else noise[0])
        if self.quantisation > 0.0:
            true = np.round(true / self.quantisation) * self.quantisation
        stamp = self.next_sample_time
        self._queue.append((stamp + self.latency, stamp, true))
        self._k = max(self._k + 1, int(math.floor(t * self.rate_hz + 1e-9)) + 1)

    def _draw_noise(self) -> np.ndarray:
        """Return the next standard-normal sample of every trial, (trials, n_joints)."""
        if self._noise_next >= self._noise.shape[1]:
            self._noise = np.stack([r.standard_normal((NOISE_BLOCK, self.n_joints))
                                    for r in self._rngs])
            self._noise_next = 0
        k = self._noise_next
        self._noise_next += 1
        return self._noise[:, k]

    def reading(self, t: float) -> Tuple[Optional[np.ndarray], Optional[float]]:
        """Return ``(angles, sample_time)`` of the latest sample delivered by ``t``."""
        while self._queue and self._queue[0][0] <= t + 1e-9:
            _, self._stamp, self._value = self._queue.pop(0)
        if self._value is None:
            return None, None
        return self._value.copy(), self._stamp
