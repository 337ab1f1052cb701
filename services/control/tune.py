"""`dronestab tune`: the linearised closed loop per axis with python-control — margins, step response, a plot.

Role: an offline analysis tool (no bus); `tests/unit/test_control_tune.py` asserts the default gains' margins.

Model per horizontal axis (tum_ardrone's identification, ANCHORS.md; ModelConfig):

    tilt:     θ(s) = E / (τ s + 1) · u(s)                 E = euler_angle_max [rad per u], τ ≈ 0.14 s
    speed:    v̇ = g·θ − c·v                                 g·tan θ linearised; c = 0.58 1/s (speed τ 1.7 s)
    position: ẋ = v
    plant:    P(s) = g·E / ((τ s + 1)·s·(s + c))           [m per u]
    delay:    e^(−s·T) as a Padé approximation of order 3–5
    control:  C(s) = Kp + Kd·s + Ki/s  on the error, with the D part acting on the measured velocity

The loop L = C·P·e^(−sT) gives the gain and phase margins. The step response is that of the reference, with D on the
measurement: y/r = (Kp + Ki/s)·P·D / (1 + L) — the same as the return from a push (an initial offset at rest).

Delays: without prediction the loop carries the measurement → actuation delay `--delay` (default
ModelConfig.loop_delay_s = 0.2 s) plus half a control period (the zero-order hold at `rate_hz`); with fusion's
prediction (ModelConfig.prediction_horizon_s, 0.08 s) only the residual max(delay − horizon, 0) + half a period remains,
the delay being the command's (ModelConfig.command_delay_s, 0.07 s): fusion compensates the measurement delays.
z (vertical-speed lag 1.25 s, 0.7 m/s per u) and yaw (yaw-rate lag 0.04 s, 100°/s per u) are analysed the same way.

The plot uses matplotlib if importable (python-control depends on it), otherwise OpenCV (the vision service's).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TextIO

import control as ct
import numpy as np
import numpy.typing as npt

from services.control.config import ControlConfig, ModelConfig, PidGains

GRAVITY_M_S2 = 9.80665
STEP_T_END_S = 15.0  # [s] step-response horizon
STEP_SAMPLES = 4001
BODE_W = np.logspace(-2, 2, 600)  # [rad/s]
Array = npt.NDArray[np.float64]


def residual_delay_s(model: ModelConfig, rate_hz: float, delay_s: float | None = None) -> float:
    """[s] Loop delay left with fusion's prediction: max(delay − horizon, 0) + half a control period, where the
    delay the prediction must cover is the command's (ModelConfig.command_delay_s: fusion compensates the
    measurement delays itself) unless `delay_s` gives one."""
    d = model.command_delay_s if delay_s is None else delay_s
    return max(d - model.prediction_horizon_s, 0.0) + 0.5 / rate_hz


def full_delay_s(model: ModelConfig, rate_hz: float, delay_s: float | None = None) -> float:
    """[s] Loop delay without prediction: the measurement → actuation delay + half a control period."""
    d = model.loop_delay_s if delay_s is None else delay_s
    return d + 0.5 / rate_hz


def xy_plant(model: ModelConfig) -> ct.TransferFunction:
    """[m per u] Tilt fraction → position, one horizontal axis."""
    tilt = ct.tf([model.euler_angle_max_rad], [model.tilt_time_constant_s, 1.0])
    return tilt * ct.tf([GRAVITY_M_S2], [1.0, model.speed_drag_1_s, 0.0])


def z_plant(model: ModelConfig) -> ct.TransferFunction:
    """[m per u] Vertical-speed fraction → height."""
    return ct.tf([model.control_vz_max_m_s], [model.vz_time_constant_s, 1.0, 0.0])


def yaw_plant(model: ModelConfig) -> ct.TransferFunction:
    """[rad per u] Yaw-rate fraction → yaw."""
    return ct.tf([model.control_yaw_rad_s], [model.yaw_rate_time_constant_s, 1.0, 0.0])


def delay_tf(delay_s: float, order: int) -> ct.TransferFunction:
    """e^(−s·delay) as a Padé approximation (1 for no delay)."""
    if delay_s <= 0.0:
        return ct.tf([1.0], [1.0])
    num, den = ct.pade(delay_s, order)
    return ct.tf(num, den)


def controller_tf(g: PidGains) -> ct.TransferFunction:
    """C(s) = Kp + Kd·s + Ki/s (the full PID on the error, for the loop)."""
    if g.ki > 0.0:
        return ct.tf([g.kd, g.kp, g.ki], [1.0, 0.0])
    return ct.tf([g.kd, g.kp], [1.0])


def reference_tf(g: PidGains) -> ct.TransferFunction:
    """The part of C that sees the reference when D acts on the measurement: Kp + Ki/s."""
    if g.ki > 0.0:
        return ct.tf([g.kp, g.ki], [1.0, 0.0])
    return ct.tf([g.kp], [1.0])


@dataclass(frozen=True)
class LoopReport:
    """One loop's margins and step response."""

    name: str
    kp: float
    kd: float
    ki: float
    delay_s: float
    pade_order: int
    stable: bool
    gain_margin_db: float  # inf if the phase never crosses -180°
    phase_margin_deg: float
    crossover_rad_s: float  # gain crossover
    phase_crossover_rad_s: float  # where the phase is -180° (nan if never)
    delay_margin_s: float  # extra delay the loop tolerates
    rise_time_s: float  # 10 → 90 %
    settling_time_s: float  # within 2 % for good
    settling_10pct_s: float  # within 10 % for good
    overshoot_pct: float
    steady_offset_per_accel: float  # [m per m/s²] offset under a constant disturbance acceleration (x/y; 0 with I)


@dataclass
class LoopData:
    """Curves for the plot."""

    report: LoopReport
    w: Array
    mag_db: Array
    phase_deg: Array
    t: Array
    y: Array


def _finite(x: float) -> float:
    return float(x) if math.isfinite(x) else float("inf") if x > 0 else float("nan")


def analyse(
    name: str, plant: ct.TransferFunction, g: PidGains, delay_s: float, order: int, accel_gain: float = 0.0
) -> LoopData:
    """Margins and reference step response of plant P under the PID g with a delay."""
    d = delay_tf(delay_s, order)
    loop = controller_tf(g) * plant * d
    gm, pm, wg, wp = ct.margin(loop)
    gm_db = 20.0 * math.log10(gm) if gm is not None and math.isfinite(gm) and gm > 0 else float("inf")
    closed = ct.feedback(loop, 1)
    stable = bool(np.all(np.real(ct.poles(closed)) < 0.0))
    t = np.linspace(0.0, STEP_T_END_S, STEP_SAMPLES)
    ref = reference_tf(g) * ct.feedback(plant * d, controller_tf(g))  # Cr·P·D / (1 + C·P·D), well conditioned
    resp = ct.step_response(ref, T=t)
    y = np.asarray(resp.outputs, dtype=np.float64).ravel()
    final = 1.0

    def settle(band: float) -> float:
        outside = np.nonzero(np.abs(y - final) > band)[0]
        if len(outside) == 0:
            return 0.0
        if outside[-1] == len(t) - 1:
            return float("inf")
        return float(t[outside[-1] + 1])

    def first(level: float) -> float:
        idx = np.nonzero(y >= level)[0]
        return float(t[idx[0]]) if len(idx) else float("inf")

    wc = float(wp) if wp is not None and math.isfinite(wp) else float("nan")
    delay_margin = math.radians(pm) / wc if math.isfinite(wc) and wc > 0 and pm > 0 else 0.0
    offset = 1.0 / (accel_gain * g.kp) if accel_gain > 0 and g.ki == 0.0 and g.kp > 0 else 0.0
    report = LoopReport(
        name=name,
        kp=g.kp,
        kd=g.kd,
        ki=g.ki,
        delay_s=delay_s,
        pade_order=order,
        stable=stable,
        gain_margin_db=gm_db,
        phase_margin_deg=float(pm),
        crossover_rad_s=wc,
        phase_crossover_rad_s=_finite(float(wg)) if wg is not None else float("nan"),
        delay_margin_s=delay_margin,
        rise_time_s=first(0.9) - first(0.1),
        settling_time_s=settle(0.02),
        settling_10pct_s=settle(0.10),
        overshoot_pct=max(float(y.max()) - final, 0.0) * 100.0,
        steady_offset_per_accel=offset,
    )
    # The Bode curves of the true delay (not its Padé fit).
    s = 1j * BODE_W
    lw = np.asarray(ct.frequency_response(controller_tf(g) * plant, BODE_W).complex, dtype=np.complex128).ravel()
    lw = lw * np.exp(-s * delay_s)
    return LoopData(report, BODE_W, 20.0 * np.log10(np.abs(lw)), np.degrees(np.unwrap(np.angle(lw))), t, y)


def analyse_config(cfg: ControlConfig, delay_s: float | None = None, order: int = 5) -> list[LoopData]:
    """The loops of a configuration: x/y with and without prediction (and the predicted gains without prediction,
    which is why the gains switch), z and yaw."""
    m = cfg.model
    res = residual_delay_s(m, cfg.rate_hz, delay_s)
    full = full_delay_s(m, cfg.rate_hz, delay_s)
    accel = GRAVITY_M_S2 * m.euler_angle_max_rad
    p = xy_plant(m)
    return [
        analyse("x/y, with prediction", p, cfg.xy, res, order, accel),
        analyse("x/y, without prediction", p, cfg.xy_unpredicted, full, order, accel),
        analyse("x/y predicted gains, no prediction", p, cfg.xy, full, order, accel),
        analyse("z, with prediction", z_plant(m), cfg.z, res, order),
        analyse("z, without prediction", z_plant(m), cfg.z, full, order),
        analyse("yaw, without prediction", yaw_plant(m), cfg.yaw, full, order),
    ]


def _fmt(x: float, spec: str) -> str:
    return format(x, spec) if math.isfinite(x) else ("inf" if x > 0 else "-")


def table(loops: list[LoopData]) -> str:
    head = (
        f"{'loop':36s} {'Kp':>5s} {'Kd':>5s} {'Ki':>5s} {'delay':>7s} {'PM':>6s} {'GM':>6s} {'wc':>6s} "
        f"{'Tdm':>6s} {'rise':>5s} {'t10%':>5s} {'t2%':>5s} {'OS':>5s}"
    )
    units = (
        f"{'':36s} {'':>5s} {'':>5s} {'':>5s} {'[ms]':>7s} {'[deg]':>6s} {'[dB]':>6s} {'[r/s]':>6s} "
        f"{'[ms]':>6s} {'[s]':>5s} {'[s]':>5s} {'[s]':>5s} {'[%]':>5s}"
    )
    lines = [head, units]
    for d in loops:
        r = d.report
        lines.append(
            f"{r.name:36s} {r.kp:5.2f} {r.kd:5.2f} {r.ki:5.2f} {r.delay_s * 1000:7.1f} "
            f"{_fmt(r.phase_margin_deg, '6.1f'):>6s} {_fmt(r.gain_margin_db, '6.1f'):>6s} "
            f"{_fmt(r.crossover_rad_s, '6.2f'):>6s} {_fmt(r.delay_margin_s * 1000, '6.0f'):>6s} "
            f"{_fmt(r.rise_time_s, '5.2f'):>5s} {_fmt(r.settling_10pct_s, '5.2f'):>5s} "
            f"{_fmt(r.settling_time_s, '5.2f'):>5s} {r.overshoot_pct:5.1f}" + ("" if r.stable else "  UNSTABLE")
        )
    return "\n".join(lines)


# --- plotting -------------------------------------------------------------------------------------------------------

COLOURS_BGR = [(180, 80, 20), (30, 140, 30), (30, 30, 200), (150, 60, 150), (20, 150, 200), (90, 90, 90)]
PLOT_LOOPS = 3  # the x/y loops go on the plot


def _plot_matplotlib(loops: list[LoopData], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(13, 8))
    ax_mag, ax_step, ax_ph, ax_info = axes[0][0], axes[0][1], axes[1][0], axes[1][1]
    for i, d in enumerate(loops[:PLOT_LOOPS]):
        b, g, r = COLOURS_BGR[i]
        colour = (r / 255, g / 255, b / 255)
        label = f"{d.report.name} (PM {d.report.phase_margin_deg:.1f}°)"
        ax_mag.semilogx(d.w, d.mag_db, color=colour, label=label)
        ax_ph.semilogx(d.w, d.phase_deg, color=colour)
        ax_step.plot(d.t, d.y, color=colour, label=d.report.name)
    ax_mag.axhline(0, color="k", lw=0.5)
    ax_ph.axhline(-180, color="k", lw=0.5)
    ax_mag.set(ylabel="|L| [dB]", title="open loop L = C·P·delay", ylim=(-60, 60))
    ax_ph.set(xlabel="ω [rad/s]", ylabel="phase [deg]", ylim=(-540, 0))
    ax_step.set(xlabel="t [s]", ylabel="position / step", title="reference step = return from a push", ylim=(0, 1.6))
    ax_mag.legend(fontsize=8)
    ax_step.legend(fontsize=8)
    for a in (ax_mag, ax_ph, ax_step):
        a.grid(True, which="both", alpha=0.3)
    ax_info.axis("off")
    ax_info.text(0, 1, table(loops), family="monospace", fontsize=6.5, va="top")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class _Panel:
    """A plot area on an OpenCV image: linear or log x, linear y, grid, curves."""

    def __init__(
        self,
        img: Any,
        box: tuple[int, int, int, int],
        xlim: tuple[float, float],
        ylim: tuple[float, float],
        logx: bool,
    ) -> None:
        self.img, self.box, self.xlim, self.ylim, self.logx = img, box, xlim, ylim, logx

    def _fx(self, x: Array) -> Array:
        x0, x1 = self.xlim
        if self.logx:
            return (np.log10(x) - math.log10(x0)) / (math.log10(x1) - math.log10(x0))
        return (x - x0) / (x1 - x0)

    def px(self, x: Array, y: Array) -> npt.NDArray[np.int32]:
        left, top, w, h = self.box
        fx = self._fx(np.asarray(x, dtype=np.float64))
        fy = (np.asarray(y, dtype=np.float64) - self.ylim[0]) / (self.ylim[1] - self.ylim[0])
        fy = np.clip(fy, -0.02, 1.02)
        return np.stack([left + fx * w, top + (1.0 - fy) * h], axis=1).astype(np.int32)

    def frame(self, xticks: list[float], yticks: list[float], xlabel: str, ylabel: str, title: str) -> None:
        import cv2

        left, top, w, h = self.box
        font = cv2.FONT_HERSHEY_SIMPLEX
        for xt in xticks:
            ((x, _),) = self.px(np.array([xt]), np.array([self.ylim[0]]))
            cv2.line(self.img, (int(x), top), (int(x), top + h), (225, 225, 225), 1)
            cv2.putText(self.img, f"{xt:g}", (int(x) - 10, top + h + 16), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
        for yt in yticks:
            ((_, y),) = self.px(np.array([self.xlim[0]]), np.array([yt]))
            cv2.line(self.img, (left, int(y)), (left + w, int(y)), (225, 225, 225), 1)
            cv2.putText(self.img, f"{yt:g}", (left - 42, int(y) + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
        cv2.rectangle(self.img, (left, top), (left + w, top + h), (0, 0, 0), 1)
        cv2.putText(self.img, xlabel, (left + w // 2 - 40, top + h + 34), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(self.img, ylabel, (left - 45, top - 8), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(self.img, title, (left + 60, top - 8), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)

    def hline(self, y: float) -> None:
        import cv2

        pts = self.px(np.array(self.xlim), np.array([y, y]))
        cv2.line(self.img, tuple(int(v) for v in pts[0]), tuple(int(v) for v in pts[1]), (0, 0, 0), 1)

    def curve(self, x: Array, y: Array, colour: tuple[int, int, int]) -> None:
        import cv2

        pts = self.px(x, y)
        cv2.polylines(self.img, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)


def _plot_opencv(loops: list[LoopData], path: Path, title: str) -> None:
    import cv2

    img = np.full((900, 1400, 3), 255, dtype=np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    wlim = (float(BODE_W[0]), float(BODE_W[-1]))
    wticks = [0.01, 0.1, 1.0, 10.0, 100.0]
    mag = _Panel(img, (70, 60, 560, 300), wlim, (-60.0, 60.0), logx=True)
    mag.frame(wticks, [-60, -40, -20, 0, 20, 40, 60], "w [rad/s]", "|L| [dB]", "open loop L = C P delay")
    mag.hline(0.0)
    ph = _Panel(img, (70, 440, 560, 300), wlim, (-540.0, 0.0), logx=True)
    ph.frame(wticks, [-540, -450, -360, -270, -180, -90, 0], "w [rad/s]", "phase [deg]", "")
    ph.hline(-180.0)
    step = _Panel(img, (760, 60, 600, 300), (0.0, STEP_T_END_S), (0.0, 1.6), logx=False)
    step.frame([0, 3, 6, 9, 12, 15], [0, 0.5, 1.0, 1.5], "t [s]", "y / step", "reference step = return from a push")
    step.hline(1.0)
    for i, d in enumerate(loops[:PLOT_LOOPS]):
        colour = COLOURS_BGR[i]
        mag.curve(d.w, d.mag_db, colour)
        ph.curve(d.w, d.phase_deg, colour)
        step.curve(d.t, d.y, colour)
        label = f"{d.report.name}: PM {d.report.phase_margin_deg:.1f} deg, delay {d.report.delay_s * 1000:.0f} ms"
        cv2.putText(img, label, (780, 400 + 22 * i), font, 0.5, colour, 1, cv2.LINE_AA)
    for j, line in enumerate(table(loops).splitlines()):
        cv2.putText(img, line, (700, 500 + 17 * j), cv2.FONT_HERSHEY_PLAIN, 0.8, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, title, (70, 30), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def plot(loops: list[LoopData], path: Path, title: str, backend: str | None = None) -> str:
    """Bode + step plot to `path` with matplotlib (a dependency of python-control) if importable, else OpenCV;
    `backend` forces one ("matplotlib" / "opencv"). Returns the backend used."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if backend is None:
        try:
            import matplotlib  # noqa: F401

            backend = "matplotlib"
        except ImportError:
            backend = "opencv"
    if backend == "matplotlib":
        _plot_matplotlib(loops, path, title)
    elif backend == "opencv":
        _plot_opencv(loops, path, title)
    else:
        raise ValueError(f"unknown plot backend {backend!r}")
    return backend


def _jsonable(x: object) -> object:
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else "inf"
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def run_tune(
    cfg: ControlConfig,
    out: TextIO,
    delay_s: float | None = None,
    order: int = 5,
    png: Path | None = None,
    json_path: Path | None = None,
) -> int:
    """Print the table, write the plot and the JSON; 0 if every loop the controller flies is stable with
    ≥ 45° of phase margin, 1 otherwise."""
    if not 3 <= order <= 8:
        raise ValueError(f"Padé order must be in [3, 8], got {order}")
    if delay_s is not None and not 0.0 <= delay_s <= 1.0:
        raise ValueError(f"delay must be in [0, 1] s, got {delay_s}")
    loops = analyse_config(cfg, delay_s, order)
    m = cfg.model
    d = m.loop_delay_s if delay_s is None else delay_s
    header = (
        f"model: tilt tau {m.tilt_time_constant_s:.3f} s, drag {m.speed_drag_1_s:.2f} 1/s, "
        f"euler_angle_max {math.degrees(m.euler_angle_max_rad):.1f} deg; loop delay {d * 1000:.0f} ms, "
        f"command delay {(m.command_delay_s if delay_s is None else delay_s) * 1000:.0f} ms, "
        f"prediction {m.prediction_horizon_s * 1000:.0f} ms, control {cfg.rate_hz:.0f} Hz, Pade order {order}"
    )
    out.write(header + "\n" + table(loops) + "\n")
    xy = loops[0].report
    out.write(
        f"x/y with prediction: steady offset {xy.steady_offset_per_accel:.3f} m per m/s^2 of constant push "
        f"(wind), PD only\n"
    )
    flown = [loops[0], loops[1], loops[3], loops[4], loops[5]]
    ok = all(ld.report.stable and ld.report.phase_margin_deg >= 45.0 for ld in flown)
    if png is not None:
        backend = plot(loops, png, header)
        out.write(f"plot: {png} ({backend})\n")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"header": header, "config": cfg.describe(), "loops": [asdict(ld.report) for ld in loops], "ok": ok}
        json_path.write_text(json.dumps(_jsonable(doc), indent=2) + "\n")
        out.write(f"json: {json_path}\n")
    if not ok:
        out.write("WARNING: a flown loop has < 45 deg of phase margin or is unstable\n")
    return 0 if ok else 1
