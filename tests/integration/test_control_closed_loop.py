"""The controller flying the simulated AR.Drone 2 in process (services/sim/drone.SimDrone; no sockets, no bus).

The loop: SimDrone ground truth, delayed by 0.1 s and with noise (5 mm position, 20 mm/s velocity, white per
sample), stands in for fusion's filtered state; a stand-in output predictor rolls it forward with tum's model and
the commands sent (as fusion's predictor will) to the time the next command acts (now + the sim's 60 ms command
latency + half a control period). `Controller.tick` at 30 Hz → ControlCommand → the link's own conversion
(`command_to_pcmd`) → `SimDrone.on_pcmd`. Indoor air (the simulator's default turbulence, 0.05 m/s² RMS, no wind).
The sim runs ~100× faster than real time: the whole file takes a few seconds.
"""

from __future__ import annotations

import math
from collections import deque
from concurrent.futures import Future

import numpy as np
import pytest

from schemas.control_command import ControlCommand
from schemas.fusion_state import FusionState
from schemas.geometry import StateVector
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest
from services.control.config import ControlConfig
from services.control.controller import Controller, Ticket
from services.link.convert import command_to_pcmd
from services.link.navdata import ArdroneState, CtrlStateMajor
from services.sim.drone import SimDrone

G = 9.80665
NS = 1_000_000_000
T0_NS = 1_700_000_000 * NS
REF_TAKEOFF = (1 << 9) | 0x11540000  # AT*REF start bit + the always-set bits


class VisionPort:
    """OpsPort: a vision service that takes every keyframe at once (land is never asked here)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, float]] = []
        self.t = 0.0

    def submit(self, verb: str, timeout_s: float, restart: bool = False) -> Future[OpsReply]:
        self.calls.append((verb, self.t))
        fut: Future[OpsReply] = Future()
        fut.set_result(OpsReply(verb=verb, ok=True, message=f"{verb} taken"))  # type: ignore[arg-type]
        return fut


class Flight:
    """SimDrone + stand-in fusion + Controller, stepped together at the control rate."""

    def __init__(self, seed: int, *, delay_s: float = 0.1, predict: bool = True, cfg: ControlConfig | None = None,
                 pos_sigma: float = 0.005, vel_sigma: float = 0.02) -> None:  # fmt: skip
        self.cfg = cfg or ControlConfig()
        self.drone = SimDrone(seed=seed)
        self.port = VisionPort()
        self.ctrl = Controller(self.cfg, self.port)
        self.rng = np.random.default_rng(seed + 1000)
        self.delay_s, self.predict = delay_s, predict
        self.pos_sigma, self.vel_sigma = pos_sigma, vel_sigma
        self.dt = self.cfg.period_s
        self.vision_used = True
        self.truth_log: deque[tuple[float, tuple[float, ...]]] = deque(maxlen=300)
        self.sent: deque[tuple[float, float | None, float | None]] = deque(maxlen=300)  # (t, roll, pitch) project
        self._record()

    # --- time and truth ---
    @property
    def t(self) -> float:
        return self.drone.t

    def now_ns(self) -> int:
        return T0_NS + round(self.t * NS)

    def _record(self) -> None:
        tr = self.drone.truth()
        p, v = tr.position_world, tr.velocity_world
        row = (p[0], p[1], p[2], v[0], v[1], v[2], tr.roll_rad, tr.pitch_rad, tr.yaw_rad, float(tr.omega_body[2]))
        self.truth_log.append((tr.t_s, tuple(float(x) for x in row)))

    def position(self) -> np.ndarray:
        return np.asarray(self.truth_log[-1][1][:3])

    # --- the stand-ins for the link's navdata and for fusion ---
    def navdata(self) -> Navdata:
        nv = self.drone.navdata_values()
        return Navdata(
            t_sample_ns=T0_NS + round(nv.t_sample_s * NS),
            flying=bool(nv.state & ArdroneState.FLY),
            emergency=bool(nv.state & ArdroneState.EMERGENCY),
            low_battery=bool(nv.state & ArdroneState.VBAT_LOW),
            battery_pct=float(nv.battery_percent),
            ctrl_state=nv.ctrl_state,
            ctrl_state_name=CtrlStateMajor(nv.ctrl_state_major).name,
            altitude=nv.altitude_mm / 1000.0,
        )

    def _truth_at(self, t: float) -> tuple[float, tuple[float, ...]]:
        for row in reversed(self.truth_log):
            if row[0] <= t + 1e-9:
                return row
        return self.truth_log[0]

    def fusion_state(self) -> FusionState:
        t_meas, r = self._truth_at(self.t - self.delay_s)
        n = self.rng.normal
        ps, vs = self.pos_sigma, self.vel_sigma
        meas = StateVector(x=r[0] + n(0, ps), y=r[1] + n(0, ps), z=r[2] + n(0, ps), vx=r[3] + n(0, vs),
                           vy=r[4] + n(0, vs), vz=r[5] + n(0, vs), roll=r[6], pitch=r[7], yaw=r[8],
                           yaw_rate=r[9])  # fmt: skip
        if self.predict:
            lat = self.drone.config.latency.command_latency_s
            t_pred = self.t + lat + 0.5 * self.dt
            pred = self._roll_forward(meas, t_meas, t_pred, lat)
        else:
            t_pred, pred = t_meas, meas
        cov = [0.0] * 100
        for i in range(3):
            cov[i * 11] = 0.01**2
        return FusionState(t_sample_ns=T0_NS + round(t_meas * NS), t_pub_ns=self.now_ns(), state=meas,
                           predicted=pred, t_predicted_ns=T0_NS + round(t_pred * NS), covariance=cov,
                           vision_used=self.vision_used, vision_lost=not self.vision_used)  # fmt: skip

    def _roll_forward(self, s: StateVector, t0: float, t1: float, latency: float) -> StateVector:
        """tum's model forward from t0 to t1 with the commands in force (sent `latency` earlier)."""
        m = self.cfg.model
        e, tau, drag = m.euler_angle_max_rad, m.tilt_time_constant_s, m.speed_drag_1_s
        x, y, z, vx, vy, roll, pitch, yaw = s.x, s.y, s.z, s.vx, s.vy, s.roll, s.pitch, s.yaw
        t, h = t0, 0.005
        while t < t1 - 1e-9:
            step = min(h, t1 - t)
            cmd = next(((cr, cp) for ts, cr, cp in reversed(self.sent) if ts <= t - latency), None)
            roll_ref, pitch_ref = (cmd[0] * e, cmd[1] * e) if cmd is not None and cmd[0] is not None else (0.0, 0.0)
            a = 1.0 - math.exp(-step / tau)
            roll += (roll_ref - roll) * a
            pitch += (pitch_ref - pitch) * a
            abx, aby = G * math.tan(pitch), -G * math.tan(roll)
            c, sn = math.cos(yaw), math.sin(yaw)
            vx += (c * abx - sn * aby - drag * vx) * step
            vy += (sn * abx + c * aby - drag * vy) * step
            x, y, z = x + vx * step, y + vy * step, z + s.vz * step
            t += step
        return StateVector(x=x, y=y, z=z, vx=vx, vy=vy, vz=s.vz, roll=roll, pitch=pitch, yaw=yaw, yaw_rate=s.yaw_rate)

    # --- the link's part ---
    def send(self, cmd: ControlCommand | None) -> None:
        pcmd = command_to_pcmd(cmd) if cmd is not None else None
        if pcmd is None:  # hover (or nothing: the link hovers on a stale command)
            self.drone.on_pcmd(0, 0.0, 0.0, 0.0, 0.0)
            self.sent.append((self.t, None, None))
        else:
            assert cmd is not None
            self.drone.on_pcmd(*pcmd)
            self.sent.append((self.t, cmd.roll, cmd.pitch))
        self.drone.on_at_traffic()

    def take_off(self) -> None:
        self.drone.on_ftrim()
        self.drone.on_at_traffic()
        self.drone.step(0.2)
        self.drone.on_ref(REF_TAKEOFF)
        for _ in range(round(10.0 / self.dt)):
            self.drone.on_at_traffic()
            self.drone.step(self.dt)
            self._record()
            if self.drone.navdata_values().ctrl_state_major == CtrlStateMajor.HOVERING and self.t > 5.0:
                break
        assert self.drone.navdata_values().ctrl_state_major == CtrlStateMajor.HOVERING
        self.run(1.0)

    # --- the control loop ---
    def tick(self):
        self.port.t = self.t
        out = self.ctrl.tick(self.fusion_state(), self.navdata(), self.now_ns())
        self.send(out.command)
        self.drone.step(self.dt)
        self._record()
        return out

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / self.dt)):
            self.tick()

    def request(self, **kw: object) -> Ticket:
        ticket = self.ctrl.request(OpsRequest(**kw), self.now_ns())  # type: ignore[arg-type]
        assert ticket.accepted, ticket.message
        return ticket

    def hold_target_xy(self) -> np.ndarray:
        cur = self.ctrl.queue.current
        assert cur is not None
        t = cur.target()
        assert t is not None
        return np.array([t.x, t.y])

    def errors_xy(self, seconds: float, target: np.ndarray) -> np.ndarray:
        out = []
        for _ in range(round(seconds / self.dt)):
            self.tick()
            out.append(np.linalg.norm(self.position()[:2] - target))
        return np.asarray(out)


def return_time(flight: Flight, target: np.ndarray, push: tuple[float, float], band_m: float, window_s: float):
    """Push the drone, then: (peak displacement, time after the hand lets go until it stays within band_m)."""
    flight.drone.push(*push)
    release = flight.drone.config.push.duration_s
    t0 = flight.t
    times, errs = [], []
    for _ in range(round(window_s / flight.dt)):
        flight.tick()
        times.append(flight.t - t0)
        errs.append(float(np.linalg.norm(flight.position()[:2] - target)))
    t_arr, e_arr = np.asarray(times), np.asarray(errs)
    after = t_arr > release
    outside = np.nonzero(after & (e_arr > band_m))[0]
    back = (t_arr[outside[-1]] - release) if len(outside) else 0.0
    return float(e_arr.max()), float(back), float(e_arr[-1])


@pytest.mark.parametrize("seed", [0, 1])
def test_hold_in_calm_air_and_return_from_a_20cm_push(seed: int) -> None:
    f = Flight(seed)
    f.take_off()
    f.request(verb="hold")
    f.run(3.0)
    target = f.hold_target_xy()
    errs = f.errors_xy(10.0, target)
    rms, worst = float(np.sqrt(np.mean(errs**2))), float(errs.max())
    print(f"seed {seed}: hold 10 s: RMS {rms * 1000:.1f} mm, max {worst * 1000:.1f} mm")
    assert rms < 0.03 and worst < 0.07  # within a few cm (turbulence 0.05 m/s², state noise, 0.1 s delay)
    peak, back, final = return_time(f, target, (0.0, 0.20), band_m=0.05, window_s=8.0)
    print(f"seed {seed}: push 20 cm: peak {peak * 100:.1f} cm, back within 5 cm {back:.2f} s after release, "
          f"{final * 1000:.0f} mm after 8 s")  # fmt: skip
    assert peak > 0.15  # the push happened
    assert back < 3.0
    assert final < 0.06
    st = f.tick().status
    assert st.mode == "hold" and st.hovering_reason == ""


def test_goto_reaches_a_target_1m_away() -> None:
    f = Flight(3)
    f.take_off()
    p0 = f.position()
    goal = (p0[0] + 1.0, p0[1], p0[2], 0.0)
    ticket = f.request(verb="goto", x=goal[0], y=goal[1], z=goal[2], yaw=goal[3])
    assert ticket.done is not None
    t0, max_cross = f.t, 0.0
    while not ticket.done.done() and f.t - t0 < 12.0:
        f.tick()
        max_cross = max(max_cross, abs(f.position()[1] - p0[1]))
    took = f.t - t0
    ok, msg = ticket.done.result(0)
    print(f"goto 1 m: {msg}; {took:.1f} s, cross-track ≤ {max_cross * 100:.1f} cm")
    assert ok and "arrived" in msg
    assert took < 8.0  # 1 m at 0.5 m/s with 0.5 m/s² is a 3 s profile
    assert max_cross < 0.06
    errs = f.errors_xy(3.0, np.array(goal[:2]))  # then it holds there
    assert errs.max() < 0.08
    assert f.ctrl.queue.current is not None and f.ctrl.queue.current.mode == "hold"


def test_init_manoeuvre_moves_right_and_up_between_the_keyframes() -> None:
    """The manoeuvre's target is 10 cm right and 15 cm up (the climb lets the mapper take the scale from the
    altimeter). Measured: ~20 cm up and only ~5 cm right when the second keyframe is taken — the vertical loop
    overshoots, the sideways part is cut short by the settle — which is still a baseline with parallax."""
    f = Flight(4)
    f.vision_used = False  # no map yet: fusion on navdata alone (the manoeuvre is exempt from the vision rules)
    f.take_off()
    yaw = f.drone.truth().yaw_rad
    ticket = f.request(verb="init")
    positions: dict[float, np.ndarray] = {}
    assert ticket.done is not None
    t0 = f.t
    while not ticket.done.done() and f.t - t0 < 20.0:
        f.tick()
        for _verb, t in f.port.calls:
            positions.setdefault(t, f.position())
    ok, msg = ticket.done.result(0)
    assert ok, msg
    assert [v for v, _ in f.port.calls] == ["keyframe", "keyframe"]
    (_, t1), (_, t2) = f.port.calls
    moved = positions[t2] - positions[t1]
    right = np.array([math.sin(yaw), -math.cos(yaw)])
    print(
        f"init: {f.t - t0:.1f} s; baseline {moved[:2] @ right * 100:.1f} cm right, "
        f"{abs(moved[:2] @ np.array([math.cos(yaw), math.sin(yaw)])) * 100:.1f} cm along, dz {moved[2] * 100:.1f} cm"
    )
    assert 0.03 < moved[:2] @ right < 0.14
    assert moved[2] == pytest.approx(0.15, abs=0.07)
    assert np.linalg.norm(moved) > 0.12


def test_without_prediction_the_slow_gains_hold_stably() -> None:
    """Fusion without its prediction: the whole delay stays in the loop; the controller switches to the slow
    gains (PM 46° at 0.22 s) and still holds within ~10 cm."""
    f = Flight(0, predict=False)
    f.take_off()
    f.request(verb="hold")
    f.run(3.0)
    assert f.ctrl.law.pid_x.gains == f.cfg.xy_unpredicted
    target = f.hold_target_xy()
    errs = f.errors_xy(10.0, target)
    print(f"no prediction: hold RMS {np.sqrt(np.mean(errs**2)) * 1000:.1f} mm, max {errs.max() * 1000:.1f} mm")
    assert errs.max() < 0.12
    _, back, final = return_time(f, target, (0.2, 0.0), band_m=0.08, window_s=10.0)
    print(f"no prediction: push 20 cm: back within 8 cm {back:.2f} s after release, {final * 1000:.0f} mm at 10 s")
    assert back < 6.0 and final < 0.10
