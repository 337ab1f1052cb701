"""The process model: the AR.Drone 2's closed-loop flight dynamics under a command, discretised, with its Jacobian.

Role: pure functions, no state, no clock. The EKF (ekf.py) calls `step(x, cmd, dt, params, F)` for every
prediction sub-step (≤ 10 ms, tum_ardrone's rule) and the output predictor (buffer.py) calls it without `F` to
propagate the mean to now + horizon.

State (world frame z up; indices below), after the paper's 10-D state plus the extras this filter carries:

    0-2  x, y, z          [m]     position of the body reference point
    3-5  vx, vy, vz       [m/s]   velocity, world frame
    6    roll φ           [rad]   about body x forward, > 0 right side down
    7    pitch θ          [rad]   about body y left, > 0 nose down
    8    yaw ψ            [rad]   about world z, > 0 counter-clockwise, wrapped to [-π, π)
    9    yaw rate r       [rad/s]
    10-11 dx, dy          [m/s²]  horizontal disturbance acceleration (turbulence, gusts), Gauss-Markov
    12   yaw offset       [rad]   navdata yaw − world yaw (the navdata yaw has no fixed zero), random walk
    13   floor            [m]     world z of the altimeter's zero: altitude = z − floor (re-based at floor steps)
    14-15 bx, by          [m/s]   navdata velocity bias, heading frame, Gauss-Markov
    16-17 ax_b, ay_b      [m/s²]  accelerometer bias (x, y; heading frame ≈ body at hover tilts), random walk
    18-19 wx, wy          [m/s]   wind: the air's velocity, world frame, random walk (`wind_states`; 0 indoors)

Input: a `Command` of fractions (project signs, schemas/control_command.py) or the firmware's hover (PCMD flag 0).

Model — tum_ardrone's closed loop (Engel et al.; constants c1..c8 in ANCHORS.md), in SI with named constants:

    φ̇ = (φ_ref − φ)/τ_tilt            φ_ref = tilt_gain · euler_angle_max · u_roll      (tum c3 = 1/τ, c4)
    θ̇ = (θ_ref − θ)/τ_tilt            θ_ref = tilt_gain · euler_angle_max · u_pitch
    ṙ = (r_ref − r)/τ_yaw,  ψ̇ = r      r_ref = yaw_rate_gain · control_yaw · u_yaw        (tum c5, c6)
    v̇z = (vz_ref − vz)/τ_vz            vz_ref = vz_gain · control_vz_max · u_vz (× vz_descent_gain if < 0)  (c7, c8)
    v̇xy = k_a·g·h(φ, θ, ψ) − c_drag·(vxy − w) + d                                      (tum c1, c2 = k_a·g/c1)
    h = (cosψ·tanθ + sinψ·tanφ/cosθ,  sinψ·tanθ − cosψ·tanφ/cosθ)

h is the horizontal part of the thrust direction R·e_z with R = Rz(ψ)·Ry(θ)·Rx(φ), divided by cosφ·cosθ (the
firmware's vertical loop tilts the thrust up to hold its climb rate, so the thrust is m·g/(cosφ·cosθ)). The paper's
eq. 5 (its measurement model g(x)) has typos: v'y = vx·sinψ − vy·cosψ should read −vx·sinψ + vy·cosψ (the second
row of Rz(−ψ)), and θ is listed twice (the second should be ψ). We use the correct rotation R above here and
Rz(−ψ) in the navdata velocity model (ekf.py). tum's own f_x, f_y use the drone's native angle signs; at small
tilt they are h's first-order terms.

The rotor drag acts on the velocity relative to the air, v − w (tum's c1 was identified indoors, w = 0): a steady
wind pushes the drone with c_drag·w, and a drone holding still in it leans into it without accelerating. Without
w the model cannot explain that steady tilt: every attitude innovation is one-signed, the fast disturbance d (tight
prior) cannot hold it, and the update leaks it through the cross-covariance attitude → velocity → position (measured
in house-frontage, 1 m/s wind: the navdata-only position ran 1.6–3.3 m away in 14 s). d stays for what is fast
(turbulence, gusts); w, a slow random walk, takes the steady part — and the trim error, which looks the same.

In the firmware's hover (PCMD flag 0) the firmware itself nulls the ground speed: a_ref = −k_hover·v − c_drag·w
(heading frame), tilt_ref = atan(a_ref/g); yaw rate and climb are 0. The wind term is the firmware's position loop
settled (services/sim/firmware.py holds its dead-reckoned position: in a steady wind it stands slightly downwind,
tilted into the wind, ground speed 0); its transient after a push is left to d and the process noise. With
k_hover = 0 the hover is zero tilt (no wind cancelled either). With gaz 0 the firmware holds altitude on the
ultrasound, which the model approximates as vz_ref = 0 (the process noise covers the difference).

Discretisation over dt (exact for every linear part, attitude held at its start value for the tilt term):
first-order lags exactly (exp(−dt/τ)); the horizontal channel is a linear drag with constant forcing, integrated
exactly; the Gauss-Markov states decay by exp(−dt/τ).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, NamedTuple

import numpy as np
import numpy.typing as npt

from dronestab.rotations import wrap_angle
from services.fusion.config import GRAVITY_M_S2, FusionConfig

Array = npt.NDArray[np.float64]

PX, PY, PZ, VX, VY, VZ, ROLL, PITCH, YAW, YAW_RATE = range(10)
DX, DY, YAW_OFFSET, FLOOR, BX, BY, BAX, BAY, WX, WY = range(10, 20)
N_STATES: Final = 20
STATE_NAMES: Final = (
    "x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "yaw_rate",
    "dx", "dy", "yaw_offset", "floor", "bx", "by", "ax_bias", "ay_bias", "wind_x", "wind_y",
)  # fmt: skip


class Command(NamedTuple):
    """A command in force: fractions in [-1, 1] with the project's signs, or the firmware's hover."""

    roll: float = 0.0  # > 0 right side down (moves −y)
    pitch: float = 0.0  # > 0 nose down (moves +x)
    yaw_rate: float = 0.0  # > 0 counter-clockwise
    vz: float = 0.0  # > 0 climbs
    hover: bool = True  # PCMD flag 0: the firmware's own hover; fractions ignored


HOVER: Final = Command()


@dataclass(frozen=True, slots=True)
class ModelParams:
    """The model constants in the form `step` uses (derived once from a FusionConfig)."""

    tilt_per_fraction_rad: float  # tilt_gain · euler_angle_max
    tilt_max_rad: float  # euler_angle_max (the hover's tilt limit)
    yaw_rate_per_fraction_rad_s: float
    vz_per_fraction_m_s: float
    vz_descent_gain: float
    tau_tilt_s: float
    tau_yaw_s: float
    tau_vz_s: float
    drag_1_s: float
    accel_gain_m_s2: float  # tilt_accel_gain · g
    hover_gain_1_s: float
    tau_disturbance_s: float  # 0: the disturbance states are off
    tau_bias_s: float  # 0: the bias states are off
    wind_states: bool  # False: w is not used (stays 0)

    @classmethod
    def from_config(cls, cfg: FusionConfig) -> ModelParams:
        return cls(
            tilt_per_fraction_rad=cfg.tilt_gain * cfg.euler_angle_max_rad,
            tilt_max_rad=cfg.euler_angle_max_rad,
            yaw_rate_per_fraction_rad_s=cfg.yaw_rate_gain * cfg.control_yaw_rad_s,
            vz_per_fraction_m_s=cfg.vz_gain * cfg.control_vz_max_m_s,
            vz_descent_gain=cfg.vz_descent_gain,
            tau_tilt_s=cfg.tilt_time_constant_s,
            tau_yaw_s=cfg.yaw_rate_time_constant_s,
            tau_vz_s=cfg.vz_time_constant_s,
            drag_1_s=cfg.drag_1_s,
            accel_gain_m_s2=cfg.tilt_accel_gain * GRAVITY_M_S2,
            hover_gain_1_s=cfg.hover_velocity_gain_1_s,
            tau_disturbance_s=cfg.disturbance_correlation_s if cfg.disturbance_states else 0.0,
            tau_bias_s=cfg.velocity_bias_correlation_s if cfg.velocity_bias_states else 0.0,
            wind_states=cfg.wind_states,
        )


_NO_DREF: Final = ((0.0,) * 5, (0.0,) * 5)


def references(
    cmd: Command, vx: float, vy: float, yaw: float, p: ModelParams, wx: float = 0.0, wy: float = 0.0
) -> tuple[float, float, float, float, tuple[tuple[float, ...], tuple[float, ...]] | None]:
    """(roll_ref, pitch_ref, yaw_rate_ref, vz_ref, dref): what the inner loops track under `cmd` (wind wx, wy).

    `dref` is None for a flying command; in hover it holds (∂roll_ref, ∂pitch_ref) / ∂(vx, vy, yaw, wx, wy).
    """
    if not cmd.hover:
        vz_ref = p.vz_per_fraction_m_s * cmd.vz
        if vz_ref < 0.0:
            vz_ref *= p.vz_descent_gain
        return (
            p.tilt_per_fraction_rad * cmd.roll,
            p.tilt_per_fraction_rad * cmd.pitch,
            p.yaw_rate_per_fraction_rad_s * cmd.yaw_rate,
            vz_ref,
            None,
        )
    k = p.hover_gain_1_s
    if k == 0.0:
        return 0.0, 0.0, 0.0, 0.0, _NO_DREF
    C = p.drag_1_s if p.wind_states else 0.0
    c, s = math.cos(yaw), math.sin(yaw)
    g = GRAVITY_M_S2
    awx = -k * vx - C * wx  # commanded acceleration, world frame: brake the ground speed, cancel the wind's drag
    awy = -k * vy - C * wy
    ahx = c * awx + s * awy  # heading frame
    ahy = -s * awx + c * awy
    pitch_ref = math.atan(ahx / g)
    roll_ref = -math.atan(ahy / g)
    lim = p.tilt_max_rad
    # d(ahx) = (−k·c, −k·s, ahy, −C·c, −C·s)·d(vx, vy, ψ, wx, wy); d(ahy) = (k·s, −k·c, −ahx, C·s, −C·c)·d(...)
    if abs(pitch_ref) > lim:
        pitch_ref = math.copysign(lim, pitch_ref)
        dp: tuple[float, ...] = _NO_DREF[0]
    else:
        f = 1.0 / (g * (1.0 + (ahx / g) ** 2))
        dp = (-k * c * f, -k * s * f, ahy * f, -C * c * f, -C * s * f)
    if abs(roll_ref) > lim:
        roll_ref = math.copysign(lim, roll_ref)
        dr: tuple[float, ...] = _NO_DREF[0]
    else:
        f = -1.0 / (g * (1.0 + (ahy / g) ** 2))
        dr = (k * s * f, -k * c * f, -ahx * f, C * s * f, -C * c * f)
    return roll_ref, pitch_ref, 0.0, 0.0, (dr, dp)


def step(x: Array, cmd: Command, dt: float, p: ModelParams, F: Array | None = None) -> Array:
    """The state `dt` seconds later under `cmd` (see module docstring). If `F` (N_STATES²) is given, the Jacobian
    ∂step/∂x is written into it (every entry)."""
    (px, py, pz, vx, vy, vz, phi, th, psi, r, dx, dy, off, fl, bx, by, bax, bay, wx, wy) = x.tolist()
    if not p.wind_states:
        wx = wy = 0.0
    phi_r, th_r, r_r, vz_r, dref = references(cmd, vx, vy, psi, p, wx, wy)

    a_t = math.exp(-dt / p.tau_tilt_s)
    a_r = math.exp(-dt / p.tau_yaw_s)
    a_z = math.exp(-dt / p.tau_vz_s)
    c = p.drag_1_s
    e_d = math.exp(-c * dt)
    beta = (1.0 - e_d) / c  # ∫ e^{−c s} ds over dt
    gamma = (dt - beta) / c  # ∫∫
    a_d = math.exp(-dt / p.tau_disturbance_s) if p.tau_disturbance_s > 0.0 else 0.0
    a_b = math.exp(-dt / p.tau_bias_s) if p.tau_bias_s > 0.0 else 0.0

    cps, sps = math.cos(psi), math.sin(psi)
    tth, tph = math.tan(th), math.tan(phi)
    cth = math.cos(th)
    hx = cps * tth + sps * tph / cth
    hy = sps * tth - cps * tph / cth
    G = p.accel_gain_m_s2
    fx = G * hx + dx + c * wx  # the forcing of v̇ = −c·v + f: tilt, disturbance, the wind's drag
    fy = G * hy + dy + c * wy

    lag_r = p.tau_yaw_s * (1.0 - a_r)
    lag_z = p.tau_vz_s * (1.0 - a_z)
    new = [
        px + beta * vx + gamma * fx,
        py + beta * vy + gamma * fy,
        pz + vz_r * dt + (vz - vz_r) * lag_z,
        vx * e_d + beta * fx,
        vy * e_d + beta * fy,
        vz_r + (vz - vz_r) * a_z,
        phi_r + (phi - phi_r) * a_t,
        th_r + (th - th_r) * a_t,
        wrap_angle(psi + r_r * dt + (r - r_r) * lag_r),
        r_r + (r - r_r) * a_r,
        dx * a_d,
        dy * a_d,
        off,
        fl,
        bx * a_b,
        by * a_b,
        bax,
        bay,
        wx,
        wy,
    ]
    if F is not None:
        F.fill(0.0)
        F.flat[:: N_STATES + 1] = 1.0
        sec2_phi = 1.0 + tph * tph
        sec2_th = 1.0 + tth * tth
        sth_c2 = math.sin(th) / (cth * cth)
        dhx = (sps * sec2_phi / cth, cps * sec2_th + sps * tph * sth_c2, -sps * tth + cps * tph / cth)
        dhy = (-cps * sec2_phi / cth, sps * sec2_th - cps * tph * sth_c2, cps * tth + sps * tph / cth)
        for j, col in enumerate((ROLL, PITCH, YAW)):
            F[PX, col] = gamma * G * dhx[j]
            F[PY, col] = gamma * G * dhy[j]
            F[VX, col] = beta * G * dhx[j]
            F[VY, col] = beta * G * dhy[j]
        F[PX, VX] = F[PY, VY] = beta
        F[PX, DX] = F[PY, DY] = gamma
        F[VX, VX] = F[VY, VY] = e_d
        F[VX, DX] = F[VY, DY] = beta
        F[PZ, VZ] = lag_z
        F[VZ, VZ] = a_z
        F[ROLL, ROLL] = F[PITCH, PITCH] = a_t
        F[YAW, YAW_RATE] = lag_r
        F[YAW_RATE, YAW_RATE] = a_r
        F[DX, DX] = F[DY, DY] = a_d
        F[BX, BX] = F[BY, BY] = a_b
        if not p.wind_states:
            F[WX, WX] = F[WY, WY] = 0.0
        else:
            F[PX, WX] = F[PY, WY] = gamma * c
            F[VX, WX] = F[VY, WY] = beta * c
        if dref is not None:  # hover: the tilt references depend on the velocity, the yaw and the wind
            w = 1.0 - a_t
            for j, col in enumerate((VX, VY, YAW, WX, WY)):
                F[ROLL, col] = w * dref[0][j]
                F[PITCH, col] = w * dref[1][j]
    return np.array(new)


@dataclass(frozen=True, slots=True)
class ProcessNoise:
    """Discrete process noise: diag(Q) = rate·dt for the random walks, σ²·(1 − a²) for the Gauss-Markov states."""

    rate: Array  # (N_STATES,) variance per second of the random-walk states (0 for the Gauss-Markov ones)
    gm_sigma2: Array  # (N_STATES,) stationary variance of the Gauss-Markov states (0 elsewhere)
    gm_tau_s: Array  # (N_STATES,) their correlation times (1 elsewhere, unused)

    @classmethod
    def from_config(cls, cfg: FusionConfig) -> ProcessNoise:
        rate = np.zeros(N_STATES)
        rate[[PX, PY, PZ]] = cfg.position_process_noise_m_sqrt_s**2
        rate[[VX, VY]] = cfg.velocity_process_noise_m_s_sqrt_s**2
        rate[VZ] = cfg.vertical_velocity_process_noise_m_s_sqrt_s**2
        rate[[ROLL, PITCH]] = cfg.attitude_process_noise_rad_sqrt_s**2
        rate[YAW] = cfg.yaw_process_noise_rad_sqrt_s**2
        rate[YAW_RATE] = cfg.yaw_rate_process_noise_rad_s_sqrt_s**2
        rate[YAW_OFFSET] = cfg.yaw_offset_process_noise_rad_sqrt_s**2
        rate[FLOOR] = cfg.floor_process_noise_m_sqrt_s**2
        if cfg.wind_states:
            rate[[WX, WY]] = cfg.wind_process_noise_m_s_sqrt_s**2
        rate[[BAX, BAY]] = cfg.accel_bias_process_noise_m_s2_sqrt_s**2
        sig2 = np.zeros(N_STATES)
        tau = np.ones(N_STATES)
        if cfg.disturbance_states:
            sig2[[DX, DY]] = cfg.disturbance_sigma_m_s2**2
            tau[[DX, DY]] = cfg.disturbance_correlation_s
        if cfg.velocity_bias_states:
            sig2[[BX, BY]] = cfg.velocity_bias_sigma_m_s**2
            tau[[BX, BY]] = cfg.velocity_bias_correlation_s
        return cls(rate=rate, gm_sigma2=sig2, gm_tau_s=tau)

    def diagonal(self, dt: float) -> Array:
        """diag(Q) for a step of dt seconds."""
        result: Array = self.rate * dt + self.gm_sigma2 * (1.0 - np.exp(-2.0 * dt / self.gm_tau_s))
        return result
