"""`dronestab fusion identify LOG`: identify the process model's constants from a flight log, by least squares.

Input: an MCAP recording (`dronestab record`, read with services.recorder.replay.RecordingReader) or a JSONL file
(one `{"topic": "link/navdata", "message": {...}}` per line; `write_jsonl` writes one) holding `link/navdata`,
`control/command` and, from the simulator, optionally `sim/truth`. Output: a table and a `[fusion]` TOML snippet
that `FusionConfig.from_toml` (and `dronestab fusion --config`) loads.

Method (re-runnable, deterministic): everything is resampled on a uniform grid (the median navdata period); the
command in force at t − D (ZOH, D the control delay) is the input; only *segments* where the drone flies under
explicit commands (PCMD flag 1, within their ttl) for ≥ `MIN_SEGMENT_S` are used, each with its own initial
conditions as free regressors, so the firmware's hover and take-off never enter a fit. Each channel is a first-order
lag, linear in its gains once the time constant is fixed: for every τ on a log grid (then a golden-section
refinement), the gains and initial conditions come from linear least squares, and τ minimises the residual
(output error: the measurement noise does not bias τ).

- tilt (roll and pitch together): θ = K·lag_τ(u·euler_angle_max) + per segment (offset, initial-tilt decay);
  also gives the control delay D (grid 0–250 ms, the minimum residual) → tilt_time_constant_s, tilt_gain,
  control_delay_s.
- horizontal speed (x and y together, world frame): v = (k_a/c)·lag_{1/c}(g·h(φ, θ, ψ)) + per segment and axis
  (initial-speed decay, constant disturbance) with h the tilt term of model.py → drag_1_s (c), tilt_accel_gain
  (k_a). Uses sim/truth velocity and attitude when present (the cleanest), else navdata (rotated by its yaw).
- yaw: ψ = K·∫lag_τ(u·control_yaw) + per segment (offset, drift, initial-rate response), on the unwrapped
  navdata yaw → yaw_rate_time_constant_s, yaw_rate_gain.
- vertical: z = ∫lag_τ(K↑·u⁺ + K↓·u⁻)·control_vz_max + per segment (offset, initial-speed response), on the
  altimeter (sim/truth z if present), only where the climb command is not 0 (with gaz 0 the firmware holds
  altitude instead) → vz_time_constant_s, vz_gain (K↑), vz_descent_gain (K↓/K↑).

A log for it: fly random steps on every channel for ~40 s (services/fusion/simdata.py `ExcitationPilot` does it
in the simulator; tests/unit/test_fusion_identify.py checks the result against the simulator's constants).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, cast

import msgspec
import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from schemas import codec, topics
from schemas.base import Message
from schemas.control_command import ControlCommand
from schemas.navdata import Navdata
from schemas.sim_truth import SimTruth
from services.fusion.config import GRAVITY_M_S2, FusionConfig
from services.fusion.model import Array

MIN_SEGMENT_S = 2.0  # [s] shortest usable stretch of commanded flight
DELAY_GRID_S = tuple(i * 0.01 for i in range(26))  # [s] control-delay candidates 0–250 ms
WINDOW_S = 3.0  # [s] fit windows of the integrating channels (speed, yaw, vertical), each with free initial state
VERTICAL_WINDOW_S = 6.0  # [s] longer: the vertical lag (~1.25 s) needs to be seen settling
GRID_POINTS = 30  # log-spaced τ candidates per channel before the refinement
GOLDEN_ITERATIONS = 24
USED_TOPICS = (topics.LINK_NAVDATA, topics.CONTROL_COMMAND, topics.SIM_TRUTH)


class IdentifyError(ValueError):
    """The log cannot be read or holds too little commanded flight."""


# --- reading logs -----------------------------------------------------------------------------------------------


def write_jsonl(path: Path, messages: Iterable[tuple[str, Message]]) -> int:
    """Write (relative topic, message) pairs as JSON lines; returns the count."""
    enc = msgspec.json.Encoder()
    n = 0
    with open(path, "wb") as f:
        for topic, msg in messages:
            f.write(enc.encode({"topic": topic, "message": msg}) + b"\n")
            n += 1
    return n


def read_messages(path: Path) -> list[tuple[str, Message]]:
    """(relative topic, message) of the navdata, commands and truth in an MCAP or JSONL log."""
    path = Path(path)
    if not path.is_file():
        raise IdentifyError(f"{path}: no such file")
    out: list[tuple[str, Message]] = []
    if path.suffix == ".mcap":
        from services.recorder import split_key
        from services.recorder.replay import RecordingReader

        for rec in RecordingReader(path):
            parts = split_key(rec.key)
            if parts is None or parts[1] not in USED_TOPICS:
                continue
            try:
                out.append((parts[1], codec.decode(rec.payload, topics.TOPICS[parts[1]])))
            except codec.SchemaError:
                continue
        return out
    dec = msgspec.json.Decoder()
    with open(path, "rb") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                obj = dec.decode(line)
                topic = obj["topic"]
                if topic not in USED_TOPICS:
                    continue
                out.append((topic, msgspec.convert(obj["message"], topics.TOPICS[topic])))
            except (msgspec.DecodeError, msgspec.ValidationError, KeyError, TypeError, ValueError) as exc:
                raise IdentifyError(f"{path}:{lineno}: {exc}") from exc
    return out


@dataclass
class LogData:
    """A log on a uniform grid (times in seconds from the first navdata sample)."""

    dt: float
    t: Array  # (K,)
    flying: npt.NDArray[np.bool_]  # (K,)
    roll: Array
    pitch: Array
    yaw: Array  # unwrapped
    altitude: Array
    v_world: Array  # (K, 2) from navdata (heading frame rotated by the navdata yaw)
    truth_v: Array | None  # (K, 2) world
    truth_rpy: Array | None  # (K, 3)
    truth_z: Array | None
    cmd_t: Array  # (C,) command sample times
    cmd_u: Array  # (C, 4) roll, pitch, yaw_rate, vz fractions (0 when hover)
    cmd_valid_until: Array  # (C,) sample time + ttl; hover commands: = sample time
    t0_ns: int = 0
    source: dict[str, str] = field(default_factory=dict)

    def command(self, delay_s: float) -> tuple[Array, npt.NDArray[np.bool_]]:
        """(u (K, 4), commanded (K,) bool): the command in force on the grid at t − delay (looked up half a grid
        step later, so a command sent exactly on a grid instant is not split by rounding)."""
        tq = self.t - delay_s + 0.5 * self.dt
        i = np.searchsorted(self.cmd_t, tq, side="right") - 1
        ok = (i >= 0) & (tq < self.cmd_valid_until[np.maximum(i, 0)])
        u = np.where(ok[:, None], self.cmd_u[np.maximum(i, 0)], 0.0)
        return u, ok & self.flying


def load(path: Path) -> LogData:
    return prepare(read_messages(path))


def prepare(messages: list[tuple[str, Message]]) -> LogData:
    nav = sorted((m for _, m in messages if isinstance(m, Navdata)), key=lambda m: m.t_sample_ns)
    cmds = sorted((m for _, m in messages if isinstance(m, ControlCommand)), key=lambda m: m.t_sample_ns)
    truth = sorted((m for _, m in messages if isinstance(m, SimTruth)), key=lambda m: m.t_sample_ns)
    if len(nav) < 100 or not cmds:
        raise IdentifyError(f"the log holds {len(nav)} navdata packets and {len(cmds)} commands: too little to fit")
    t0 = nav[0].t_sample_ns
    tn = np.array([(m.t_sample_ns - t0) * 1e-9 for m in nav])
    keep = np.concatenate([[True], np.diff(tn) > 0])
    tn = tn[keep]
    nav = [m for m, k in zip(nav, keep, strict=True) if k]
    dt = float(np.median(np.diff(tn)))
    grid = np.arange(0.0, tn[-1], dt)

    def interp(values: Iterable[float]) -> Array:
        return cast(Array, np.interp(grid, tn, np.fromiter(values, float)))

    yaw = np.unwrap(np.array([m.yaw for m in nav]))
    vxh = np.array([m.v_body.x for m in nav])
    vyh = np.array([m.v_body.y for m in nav])
    c, s = np.cos(yaw), np.sin(yaw)
    vw = np.stack([interp(c * vxh - s * vyh), interp(s * vxh + c * vyh)], axis=1)
    flying = np.interp(grid, tn, np.array([1.0 if m.flying else 0.0 for m in nav])) > 0.999
    truth_v = truth_rpy = truth_z = None
    if len(truth) > 10:
        tt = np.array([(m.t_sample_ns - t0) * 1e-9 for m in truth])
        qs = np.array([[m.T_world_body.orientation.w, m.T_world_body.orientation.x,
                        m.T_world_body.orientation.y, m.T_world_body.orientation.z] for m in truth])  # fmt: skip
        w, x, y, z = qs.T
        roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
        tyaw = np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        truth_rpy = np.stack([np.interp(grid, tt, a) for a in (roll, pitch, tyaw)], axis=1)
        truth_v = np.stack([np.interp(grid, tt, [m.v_world.x for m in truth]),
                            np.interp(grid, tt, [m.v_world.y for m in truth])], axis=1)  # fmt: skip
        truth_z = np.interp(grid, tt, [m.T_world_body.position.z for m in truth])
    cmd_list = cmds
    cmd_t = np.array([(m.t_sample_ns - t0) * 1e-9 for m in cmd_list])
    cmd_u = np.array([[0.0] * 4 if m.hover else [m.roll, m.pitch, m.yaw_rate, m.vz] for m in cmd_list])
    valid = np.array([(m.t_sample_ns - t0) * 1e-9 + (0.0 if m.hover else m.ttl_ms * 1e-3) for m in cmd_list])
    return LogData(
        dt=dt,
        t=grid,
        flying=flying,
        roll=interp(m.roll for m in nav),
        pitch=interp(m.pitch for m in nav),
        yaw=np.interp(grid, tn, yaw),
        altitude=interp(m.altitude for m in nav),
        v_world=vw,
        truth_v=truth_v,
        truth_rpy=truth_rpy,
        truth_z=truth_z,
        cmd_t=cmd_t,
        cmd_u=cmd_u,
        cmd_valid_until=valid,
        t0_ns=t0,
    )


# --- fitting ----------------------------------------------------------------------------------------------------


def segments(mask: npt.NDArray[np.bool_], dt: float, min_s: float = MIN_SEGMENT_S) -> list[tuple[int, int]]:
    """[start, end) index ranges where mask is True for at least min_s."""
    idx = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    runs = list(zip(idx[::2], idx[1::2], strict=True))  # (start, end) pairs of the True runs
    n_min = round(min_s / dt)
    return [(int(a), int(b)) for a, b in runs if b - a >= n_min]


def windows(segs: list[tuple[int, int]], dt: float, window_s: float) -> list[tuple[int, int]]:
    """The segments cut into windows of about window_s (each window gets its own initial conditions, so the
    disturbances that an integrating channel accumulates over a long segment do not enter the fit)."""
    out = []
    n = max(2, round(window_s / dt))
    for a, b in segs:
        k = max(1, (b - a) // n)
        edges = np.linspace(a, b, k + 1).round().astype(int)
        out += [(int(x), int(y)) for x, y in itertools.pairwise(edges)]
    return out


def lag(u: Array, tau: float, dt: float) -> Array:
    """Unit-gain first-order lag of u (ZOH-exact), zero initial state."""
    a = math.exp(-dt / tau)
    return np.asarray(lfilter([0.0, 1.0 - a], [1.0, -a], u, axis=0))


def integrate(y: Array, dt: float) -> Array:
    out: Array = np.concatenate([np.zeros((1, *y.shape[1:])), np.cumsum(y[:-1], axis=0) * dt])
    return out


@dataclass
class Fit:
    tau: float
    gains: Array
    rms: float  # residual RMS
    r2: float
    samples: int


def fit_tau(
    build: Callable[[float], tuple[Array, Array, int]], tau_lo: float, tau_hi: float, refine: bool = True
) -> Fit:
    """Minimise the LS residual over τ: `build(τ)` returns (A, y, n_gains); grid then golden section."""

    def solve(tau: float) -> tuple[float, Array, Array, Array]:
        A, y, _ = build(tau)
        # Normal equations (tall, thin, well-conditioned A: a few gains and per-window initial conditions).
        coef = cast(Array, np.linalg.solve(A.T @ A + 1e-12 * np.eye(A.shape[1]), A.T @ y))
        res = y - A @ coef
        return float(res @ res), coef, A, y

    taus = np.geomspace(tau_lo, tau_hi, GRID_POINTS)
    costs = [solve(float(t))[0] for t in taus]
    k = int(np.argmin(costs))
    if not refine:
        cost, coef, _, y = solve(float(taus[k]))
        return Fit(float(taus[k]), coef[: build(float(taus[k]))[2]], math.sqrt(cost / len(y)), 0.0, len(y))
    lo, hi = math.log(taus[max(k - 1, 0)]), math.log(taus[min(k + 1, len(taus) - 1)])
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = solve(math.exp(a))[0], solve(math.exp(b))[0]
    for _ in range(GOLDEN_ITERATIONS):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = solve(math.exp(a))[0]
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = solve(math.exp(b))[0]
    tau = math.exp(0.5 * (lo + hi))
    cost, coef, _, y = solve(tau)
    _, _, n_gains = build(tau)
    var = float(np.var(y)) * len(y)
    return Fit(tau, coef[:n_gains], math.sqrt(cost / len(y)), 1.0 - cost / var if var > 0 else 0.0, len(y))


def _segment_regressors(segs: list[tuple[int, int]], n: int, columns: Callable[[Array], list[Array]]) -> Array:
    """Block columns: for each segment, `columns(t − t_start)` on its rows, zero elsewhere."""
    cols = []
    offset = 0
    for a, b in segs:
        tl = np.arange(b - a, dtype=float)
        for c in columns(tl):
            col = np.zeros(n)
            col[offset : offset + b - a] = c
            cols.append(col)
        offset += b - a
    return np.stack(cols, axis=1)


@dataclass
class Identified:
    values: dict[str, float]
    rows: list[tuple[str, float, float, str, str]]  # name, identified, default, unit, fit note
    sources: dict[str, str]


def identify(data: LogData, cfg: FusionConfig | None = None) -> Identified:
    """Identify every constant (see module docstring)."""
    cfg = cfg or FusionConfig()
    dt = data.dt
    emax, yaw_max, vz_max = cfg.euler_angle_max_rad, cfg.control_yaw_rad_s, cfg.control_vz_max_m_s

    # --- tilt and the control delay (the delay by the coarse τ grid, then τ refined at that delay) ---
    def tilt_fit(delay: float, refine: bool) -> tuple[Fit, list[tuple[int, int]]] | None:
        u, ok = data.command(delay)
        segs = segments(ok, dt)
        if not segs:
            return None
        y = np.concatenate([np.concatenate([att[a:b] for a, b in segs]) for att in (data.roll, data.pitch)])

        def build(tau: float) -> tuple[Array, Array, int]:
            g = np.concatenate([lag(u[a:b, i] * emax, tau, dt) for i in (0, 1) for a, b in segs])
            n = len(g) // 2
            ic = _segment_regressors(segs, n, lambda tl: [np.ones_like(tl), np.exp(-tl * dt / tau)])
            z = np.zeros_like(ic)
            return np.column_stack([g, np.vstack([np.hstack([ic, z]), np.hstack([z, ic])])]), y, 1

        return fit_tau(build, 0.02, 1.0, refine), segs

    coarse = [(f[0].rms, d) for d in DELAY_GRID_S if (f := tilt_fit(d, refine=False)) is not None]
    if not coarse:
        raise IdentifyError(f"no stretch of ≥ {MIN_SEGMENT_S} s of commanded flight in the log")
    delay = min(coarse)[1]
    fine = [(f[0].rms, d) for d in (delay - dt, delay + dt) if d >= 0.0 and (f := tilt_fit(d, refine=False))]
    delay = min([*fine, min(coarse)])[1]
    result = tilt_fit(delay, refine=True)
    assert result is not None
    tilt, segs_tilt = result
    u, ok = data.command(delay)

    # --- horizontal speed ---
    if data.truth_v is not None and data.truth_rpy is not None:
        rpy, v, src_v = data.truth_rpy, data.truth_v, "sim/truth velocity and attitude"
    else:
        rpy = np.stack([data.roll, data.pitch, data.yaw], axis=1)
        v, src_v = data.v_world, "navdata velocity and attitude"
    phi, th, psi = rpy[:, 0], rpy[:, 1], rpy[:, 2]
    hx = np.cos(psi) * np.tan(th) + np.sin(psi) * np.tan(phi) / np.cos(th)
    hy = np.sin(psi) * np.tan(th) - np.cos(psi) * np.tan(phi) / np.cos(th)
    forcing = GRAVITY_M_S2 * np.stack([hx, hy], axis=1)
    segs_v = windows(segments(data.flying & ok, dt), dt, WINDOW_S)
    yv = np.concatenate([v[a:b, i] for i in (0, 1) for a, b in segs_v])

    def build_v(tau: float) -> tuple[Array, Array, int]:
        g = np.concatenate([lag(forcing[a:b, i], tau, dt) for i in (0, 1) for a, b in segs_v])
        n = len(g) // 2
        ic = _segment_regressors(segs_v, n, lambda tl: [np.exp(-tl * dt / tau), 1.0 - np.exp(-tl * dt / tau)])
        z = np.zeros_like(ic)
        return np.column_stack([g, np.vstack([np.hstack([ic, z]), np.hstack([z, ic])])]), yv, 1

    speed = fit_tau(build_v, 0.3, 10.0)
    drag = 1.0 / speed.tau
    accel_gain = float(speed.gains[0]) * drag

    # --- yaw ---
    yaw_segs = windows(segs_tilt, dt, WINDOW_S)
    yy = np.concatenate([data.yaw[a:b] - data.yaw[a] for a, b in yaw_segs])

    def build_yaw(tau: float) -> tuple[Array, Array, int]:
        g = np.concatenate([integrate(lag(u[a:b, 2] * yaw_max, tau, dt), dt) for a, b in yaw_segs])
        ic = _segment_regressors(
            yaw_segs, len(g), lambda tl: [np.ones_like(tl), tl * dt, tau * (1.0 - np.exp(-tl * dt / tau))]
        )
        return np.column_stack([g, ic]), yy, 1

    yaw = fit_tau(build_yaw, 0.005, 0.5)

    # --- vertical (only where the climb command is not 0) ---
    z_meas, src_z = (data.truth_z, "sim/truth z") if data.truth_z is not None else (data.altitude, "altimeter")
    segs_z = windows(segments(ok & (np.abs(u[:, 3]) > 1e-6), dt), dt, VERTICAL_WINDOW_S)
    if not segs_z:
        raise IdentifyError("no stretch of commanded flight with a non-zero climb command")
    yz = np.concatenate([z_meas[a:b] - z_meas[a] for a, b in segs_z])

    def build_z(tau: float) -> tuple[Array, Array, int]:
        up = np.concatenate([integrate(lag(np.maximum(u[a:b, 3], 0.0) * vz_max, tau, dt), dt) for a, b in segs_z])
        dn = np.concatenate([integrate(lag(np.minimum(u[a:b, 3], 0.0) * vz_max, tau, dt), dt) for a, b in segs_z])

        def cols(tl: Array) -> list[Array]:
            e = 1.0 - np.exp(-tl * dt / tau)
            return [np.ones_like(tl), tau * e, tau * (tl * dt - tau * e)]  # offset, initial speed, constant accel

        ic = _segment_regressors(segs_z, len(up), cols)
        return np.column_stack([up, dn, ic]), yz, 2

    vert = fit_tau(build_z, 0.1, 5.0)
    k_up, k_dn = float(vert.gains[0]), float(vert.gains[1])

    values = {
        "tilt_time_constant_s": round(tilt.tau, 4),
        "tilt_gain": round(float(tilt.gains[0]), 4),
        "control_delay_s": round(delay, 3),
        "drag_1_s": round(drag, 4),
        "tilt_accel_gain": round(accel_gain, 4),
        "yaw_rate_time_constant_s": round(yaw.tau, 4),
        "yaw_rate_gain": round(float(yaw.gains[0]), 4),
        "vz_time_constant_s": round(vert.tau, 4),
        "vz_gain": round(k_up, 4),
        "vz_descent_gain": round(k_dn / k_up if k_up != 0 else 1.0, 4),
    }
    notes = {
        "tilt_time_constant_s": (
            f"roll+pitch, {tilt.samples} samples, rms {math.degrees(tilt.rms):.2f}°, R² {tilt.r2:.3f}"
        ),
        "tilt_gain": "same fit",
        "control_delay_s": f"min residual over {DELAY_GRID_S[0]:.0f}–{DELAY_GRID_S[-1] * 1000:.0f} ms",
        "drag_1_s": f"{src_v}, {speed.samples} samples, rms {speed.rms * 1000:.0f} mm/s, R² {speed.r2:.3f}",
        "tilt_accel_gain": "same fit",
        "yaw_rate_time_constant_s": f"navdata yaw, {yaw.samples} samples, rms {math.degrees(yaw.rms):.2f}°",
        "yaw_rate_gain": "same fit",
        "vz_time_constant_s": f"{src_z}, {vert.samples} samples, rms {vert.rms * 1000:.0f} mm, R² {vert.r2:.3f}",
        "vz_gain": "same fit (climbing)",
        "vz_descent_gain": "same fit (descending / climbing)",
    }
    units = {f: FusionConfig.__dataclass_fields__[f].metadata["unit"] for f in values}
    defaults = {f: float(getattr(FusionConfig(), f)) for f in values}
    rows = [(k, v, defaults[k], units[k], notes[k]) for k, v in values.items()]
    return Identified(values, rows, {"speed": src_v, "vertical": src_z})


def format_table(res: Identified) -> str:
    lines = [f"{'constant':26s} {'identified':>11s} {'default':>9s} {'unit':6s} fit"]
    for name, v, d, unit, note in res.rows:
        lines.append(f"{name:26s} {v:11.4f} {d:9.4f} {unit:6s} {note}")
    return "\n".join(lines)


def run(path: Path, toml_out: Path | None, out: TextIO, cfg: FusionConfig | None = None) -> int:
    """The CLI: identify, print the table and the TOML snippet (also written to toml_out if given)."""
    try:
        res = identify(load(path), cfg)
    except IdentifyError as exc:
        print(f"dronestab fusion identify: {exc}", file=out)
        return 2
    print(format_table(res), file=out)
    snippet = FusionConfig.toml_snippet(res.values, {k: f"identified from {Path(path).name}" for k in res.values})
    print("", file=out)
    print(snippet, file=out, end="")
    if toml_out is not None:
        toml_out.write_text(snippet)
        print(f"# written to {toml_out}", file=out)
    return 0
