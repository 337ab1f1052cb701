"""Wind, gusts and air turbulence acting on the simulated drone, and the seeded random processes behind them.

Role: `SimDrone` (drone.py) steps one `Wind` per physics step (single thread, simulation time, no wall clock).
The mean wind is an air velocity: dynamics.py applies drag to the drone's velocity **relative to the air**, so a
steady wind pushes the drone and the firmware must lean into it. Gusts and turbulence are random accelerations,
each a first-order Gauss-Markov (Ornstein-Uhlenbeck) process per world axis — the first-order form of the Dryden
shaping filters, with correlation time τ (Dryden's L/V) and stationary RMS σ — discretised exactly:

    x[k+1] = φ·x[k] + σ·√(1 − φ²)·n[k],  φ = exp(−h/τ),  n ~ N(0, 1)

so the statistics do not depend on the step h. Processes start from their stationary distribution.

Randomness: every consumer draws from its own `NormalStream`, a child of the run's seed named by a fixed stream
id (`rng_for(seed, stream)`), so runs are bit-identical for a seed and adding a draw in one component never shifts
another's sequence. Normals are drawn in blocks and handed out as Python floats (fast in the per-step loop).
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Final

import numpy as np

from services.sim.config import WindConfig

NORMAL_BLOCK: Final = 4096
"""Normals drawn per refill of a `NormalStream` (any value gives the same sequence; it only trades memory for
speed)."""


class Stream(IntEnum):
    """Fixed ids of the independent random streams of one run (never renumber: seeds would change meaning)."""

    WIND_TURBULENCE = 1
    WIND_GUST = 2
    SENSOR_SETUP = 10  # per-run constants: biases, offsets, scale errors, clock start
    ATTITUDE = 11
    YAW = 12
    ULTRASOUND = 13
    VELOCITY = 14
    IMU = 15
    MAGNETO = 16
    PRESSURE = 17
    EVENTS = 18  # normals drawn on commands (AT*FTRIM residual)
    EVENTS_UNIFORM = 19  # uniforms drawn on commands (yaw jump at take-off)


def rng_for(seed: int, stream: Stream) -> np.random.Generator:
    """The generator of `stream` for the run `seed` (independent of every other stream)."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(int(stream),)))


class NormalStream:
    """Standard normal draws from a seeded generator, one Python float at a time, refilled in blocks."""

    __slots__ = ("_buf", "_i", "_rng")

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf = self._rng.standard_normal(NORMAL_BLOCK).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]


class OrnsteinUhlenbeck:
    """A scalar first-order Gauss-Markov process: stationary RMS `sigma`, correlation time `tau_s`.

    `sigma` 0 gives a process that stays 0. The first value is drawn from the stationary distribution.
    """

    __slots__ = ("_h", "_phi", "_q", "sigma", "tau_s", "value")

    def __init__(self, sigma: float, tau_s: float, first_normal: float) -> None:
        if sigma < 0.0 or tau_s <= 0.0:
            raise ValueError(f"OrnsteinUhlenbeck needs sigma >= 0 and tau_s > 0, got {sigma}, {tau_s}")
        self.sigma = sigma
        self.tau_s = tau_s
        self.value = sigma * first_normal
        self._h = -1.0
        self._phi = 0.0
        self._q = 0.0

    def step(self, h: float, normal: float) -> float:
        """Advance by `h` seconds with the standard normal `normal`; returns the new value."""
        if h != self._h:
            self._h = h
            self._phi = math.exp(-h / self.tau_s)
            self._q = self.sigma * math.sqrt(max(0.0, 1.0 - self._phi * self._phi))
        self.value = self._phi * self.value + self._q * normal
        return self.value


class Wind:
    """Mean wind (an air velocity) plus gusts and turbulence (random accelerations), in the world frame (z up)."""

    def __init__(self, config: WindConfig, seed: int) -> None:
        self.config = config
        self._turb_n = NormalStream(rng_for(seed, Stream.WIND_TURBULENCE))
        self._gust_n = NormalStream(rng_for(seed, Stream.WIND_GUST))
        ratios = (1.0, 1.0, config.vertical_ratio)
        turb_rms, turb_tau = config.turbulence_accel_rms_m_s2, config.turbulence_correlation_s
        self._turb = [OrnsteinUhlenbeck(turb_rms * r, turb_tau, self._turb_n.next()) for r in ratios]
        gust_rms, gust_tau = config.gust_accel_rms_m_s2, config.gust_correlation_s
        self._gust = [OrnsteinUhlenbeck(gust_rms * r, gust_tau, self._gust_n.next()) for r in ratios]
        c, s = math.cos(config.mean_direction_rad), math.sin(config.mean_direction_rad)
        self._mean = (config.mean_speed_m_s * c, config.mean_speed_m_s * s, 0.0)

    def step(self, h: float) -> None:
        """Advance the random processes by `h` seconds (six normal draws, always: the sequence never depends on
        which RMS values are zero)."""
        for p in self._turb:
            p.step(h, self._turb_n.next())
        for p in self._gust:
            p.step(h, self._gust_n.next())

    def set_mean_speed(self, speed_m_s: float) -> None:
        """Change the mean wind speed [m/s] (0-15), keeping its direction (scenario events)."""
        if not 0.0 <= speed_m_s <= 15.0:
            raise ValueError(f"mean wind speed {speed_m_s} m/s is outside [0, 15] m/s")
        c, s = math.cos(self.config.mean_direction_rad), math.sin(self.config.mean_direction_rad)
        self._mean = (speed_m_s * c, speed_m_s * s, 0.0)

    def air_velocity_world(self) -> tuple[float, float, float]:
        """[m/s] The mean wind: velocity of the air, world frame (x, y, z)."""
        return self._mean

    def disturbance_accel_world(self) -> tuple[float, float, float]:
        """[m/s²] Gust + turbulence acceleration on the drone, world frame (x, y, z)."""
        t, g = self._turb, self._gust
        return (t[0].value + g[0].value, t[1].value + g[1].value, t[2].value + g[2].value)

    def equivalent_wind_world(self, drag_per_mass_1_s: float) -> tuple[float, float, float]:
        """[m/s] The air velocity that, through linear drag `drag_per_mass_1_s`, would push as mean wind + gusts
        do: what an onboard wind estimator would report. Turbulence is left out (too fast to estimate)."""
        g = self._gust
        k = 1.0 / drag_per_mass_1_s if drag_per_mass_1_s > 0.0 else 0.0
        m = self._mean
        return (m[0] + k * g[0].value, m[1] + k * g[1].value, m[2] + k * g[2].value)


def ou_position_variance(sigma: float, tau_s: float, duration_s: float) -> float:
    """[m²] Variance of ∫₀ᵀ b dt for a stationary OU process b (RMS `sigma`, correlation `tau_s`): the dead-reckoning
    drift a velocity bias causes over `duration_s`. 2σ²τ·(T − τ·(1 − e^(−T/τ)))."""
    t = duration_s
    return 2.0 * sigma * sigma * tau_s * (t - tau_s * (1.0 - math.exp(-t / tau_s)))
