"""Several drones on one bus: two `dronestab up --sim ... --drone-id dN --connect ROUTER` stacks (simulators on their
own 127.0.0.N) on one test router, both take off and hold; a command on d2's `control/command` and ops requests to
d2 reach d2's simulated drone and never d3's; the viewer of both drone ids logs each under `/<drone_id>/`.

Also, without processes: the several-drone viewer (`services/viewer/drones.py`) logging scripted messages of two
drones into one file, each drone's messages under its own root only.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from dronestab.bus import Bus
from schemas import topics
from schemas.base import now_ns
from schemas.control_command import ControlCommand
from schemas.control_status import ControlStatus
from schemas.geometry import Pose, Vec3
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest
from schemas.sim_truth import SimTruth
from services.ops.mission import hold_here
from services.viewer import blueprint as bp
from services.viewer.bridge import Sinks, ViewerConfig, open_recording
from services.viewer.drones import DronesViewer
from tests.integration.conftest import wait_until

MS = 1_000_000  # [ns]
DRONES = ("d2", "d3")  # nothing below is special to two: any list of ids works
MARKER = (0.123, -0.321)  # roll, pitch fractions of the injected command: no controller sends exactly these
STACK_SERVICES = ("sim", "link", "fusion", "control")  # `up --oracle-vision`: no vision service


def _rrd_translations(path: Path) -> dict[str, list[list[float]]]:
    """Transform3D translations per entity path (temporal rows only)."""
    out: dict[str, list[list[float]]] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith(":translation"):
                for v in batch.column(name).to_pylist():
                    if v:
                        out.setdefault(chunk.entity_path, []).extend(v)
    return out


# --- the several-drone viewer without a bus ------------------------------------------------------------------------


class _NoBus:
    """Stands in for dronestab.bus.Bus: the test feeds each bridge's inbox directly."""

    service = "viewer"

    def __init__(self, drone_id: str) -> None:
        self.drone_id = drone_id
        self.closed = False

    def subscribe(self, *args: object) -> None:
        pass

    def sibling(self, drone_id: str) -> _NoBus:
        return _NoBus(drone_id)

    def close(self) -> None:
        self.closed = True


def test_drones_viewer_logs_each_drone_under_its_own_root(tmp_path) -> None:
    path = tmp_path / "drones.rrd"
    rec, _ = open_recording("+".join(DRONES), Sinks(save=path), bp.drones_blueprint(list(DRONES)))
    stop = threading.Event()
    viewer = DronesViewer(_NoBus(DRONES[0]), rec, ViewerConfig(video="off"), stop, None)  # type: ignore[arg-type]
    for d in DRONES:
        assert viewer.add(d)
    assert not viewer.add(DRONES[0])  # once per drone
    t0 = now_ns()
    for k, d in enumerate(DRONES):  # drone k flies at x = k + 1: whatever lands under /d/ must be its own
        inbox = viewer.drones[d].bridge.inbox
        for i in range(10):
            truth = SimTruth(t_sample_ns=t0 + i * 40 * MS, T_world_body=Pose(position=Vec3(k + 1.0, 0.1 * i, 1.0)))
            inbox.put(topics.SIM_TRUTH, truth)
            inbox.put(topics.LINK_NAVDATA, Navdata(t_sample_ns=t0 + i * 40 * MS, battery_pct=50.0 + k))
    stop.set()
    results = viewer.run(lambda line: None)
    rec.flush()
    rec.disconnect()
    viewer.close()
    assert sorted(results) == sorted(DRONES)
    assert all(st.handler_errors == 0 and st.messages[topics.SIM_TRUTH] == 10 for _, st in results.values())
    assert viewer.drones[DRONES[0]].bus is viewer.home  # the first drone uses the session's own bus
    assert all(d.bus.closed for k, d in viewer.drones.items() if k != DRONES[0])  # the siblings were closed
    poses = _rrd_translations(path)
    assert not [e for e in poses if e.startswith("/world")], sorted(poses)  # nothing outside a drone's root
    for k, d in enumerate(DRONES):
        xs = np.array(poses[f"/{d}/{bp.TRUTH_BODY}"])[:, 0]
        assert len(xs) == 10 and np.allclose(xs, k + 1.0), (d, xs)


# --- `dronestab up` for one drone among several: the command line ------------------------------------------------


def test_up_joins_an_outside_router_under_its_drone_id(monkeypatch, tmp_path) -> None:
    import services.supervisor.supervisor as supervisor
    from dronestab import cli

    made: list[dict[str, object]] = []

    class FakeSupervisor:
        def __init__(self, specs: list[supervisor.ServiceSpec], **kwargs: object) -> None:
            made.append({"specs": {s.name: s.argv for s in specs}, **kwargs})
            self.stop_requested = threading.Event()

        def run(self, duration_s: float | None = None) -> int:
            return 0

    monkeypatch.setattr(supervisor, "Supervisor", FakeSupervisor)
    monkeypatch.chdir(tmp_path)
    ep = "tcp/127.0.0.1:7999"
    for k, d in enumerate(DRONES):
        argv = ["up", "--sim", "college-room", "--address", f"127.0.0.{k + 2}", "--drone-id", d, "--oracle-vision",
                "--no-video", "--connect", ep]  # fmt: skip
        assert cli.main(argv) == 0
    assert cli.main(["up", "--sim", "college-room"]) == 0  # alone: its own router, as before
    for k, (d, m) in enumerate(zip(DRONES, made, strict=False)):
        specs = m["specs"]
        assert isinstance(specs, dict)
        assert m["router_listen"] == () and m["connect"] == (ep,) and m["drone_id"] == d  # no router of its own
        sim, link = list(specs["sim"]), list(specs["link"])
        assert sim[sim.index("--address") + 1] == f"127.0.0.{k + 2}" and "--no-video" in sim and "--no-video" in link
        assert link[link.index("--drone") + 1] == f"127.0.0.{k + 2}" and "vision" not in specs
        run_dir = Path(str(m["run_dir"]))
        assert run_dir.name.endswith(f"-{d}")  # two stacks started in the same second get two folders
        assert sim[sim.index("--truth-file") + 1] == str(run_dir / "truth.tum")
    assert made[-1]["router_listen"] == ("tcp/127.0.0.1:7447",) and made[-1]["connect"] == ("tcp/127.0.0.1:7447",)
    assert cli.main(["view", "--all", "--drone-id", "d2", "--save", "x.rrd"]) == 2  # one or the other


# --- two stacks on one router ---------------------------------------------------------------------------------------


def _pcmds(log: Path) -> list[dict[str, float]]:
    """The PCMDs a simulated drone received (its --fault-log, JSON lines, flushed at 100 Hz)."""
    if not log.exists():
        return []
    out = []
    for line in log.read_text().splitlines():
        try:
            ev = json.loads(line)
        except json.JSONDecodeError:  # the last line may be half written
            continue
        if ev.get("event") == "pcmd":
            out.append(ev)
    return out


def _is_marker(p: dict[str, float]) -> bool:
    # the link keeps roll's sign and flips pitch (services/link/convert.py): test magnitudes
    return p["flag"] == 1 and abs(abs(p["roll"]) - MARKER[0]) < 1e-4 and abs(abs(p["pitch"]) - abs(MARKER[1])) < 1e-4


def _request(bus: Bus, verb: str, timeout_s: float, **kw: float) -> OpsReply:
    req = OpsRequest(verb=verb, timeout_s=timeout_s, requester="test", **kw)  # type: ignore[arg-type]
    return bus.request(verb, req, timeout_s=timeout_s + 1.0)


@pytest.mark.integration
@pytest.mark.slow
def test_two_stacks_on_one_router_hold_apart(router_endpoint, bus_factory, tmp_path) -> None:
    base = 40 + (os.getpid() % 50) * 4  # 127.0.0.N per drone, apart from other tests' addresses
    env = {**os.environ, "RUST_LOG": "error"}
    stacks: dict[str, subprocess.Popen[bytes]] = {}
    pcmd_logs = {d: tmp_path / d / "pcmd.jsonl" for d in DRONES}
    rrd = tmp_path / "drones.rrd"
    viewer: subprocess.Popen[bytes] | None = None
    outs = []
    try:
        for k, d in enumerate(DRONES):
            (tmp_path / d).mkdir()
            deployment = tmp_path / d / "deployment.toml"  # the sim logs every PCMD it receives
            deployment.write_text(f'[sim]\nfault_log = "{pcmd_logs[d]}"\n')
            argv = [sys.executable, "-m", "dronestab", "up", "--sim", "college-room", "--address",
                    f"127.0.0.{base + k}", "--drone-id", d, "--oracle-vision", "--no-video", "--connect",
                    router_endpoint, "--seed", str(k),
                    "--run-dir", str(tmp_path / d), "--config", str(deployment), "--duration", "100"]  # fmt: skip
            outs.append((tmp_path / d / "up.out").open("wb"))
            stacks[d] = subprocess.Popen(argv, stdout=outs[-1], stderr=subprocess.STDOUT, env=env)
        view_argv = [sys.executable, "-m", "dronestab", "view", "--save", str(rrd), "--video", "off", "--connect",
                     router_endpoint] + [a for d in DRONES for a in ("--drone-id", d)]  # fmt: skip
        viewer = subprocess.Popen(view_argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)

        buses = {d: bus_factory("tester", d) for d in DRONES}
        for d, bus in buses.items():
            for service in (*STACK_SERVICES, "viewer"):  # every stack's own tokens, and the viewer's under each id
                assert bus.wait_alive(service, 60), f"{d}: {service} never came up:\n{_out(tmp_path, d)}"
        nav = {d: b.subscribe_latest(topics.LINK_NAVDATA, Navdata) for d, b in buses.items()}
        status = {d: b.subscribe_latest(topics.CONTROL_STATUS, ControlStatus) for d, b in buses.items()}
        truth = {d: b.subscribe_fifo(topics.SIM_TRUTH, SimTruth, maxlen=100_000) for d, b in buses.items()}
        seen_on_d3: list[ControlCommand] = []
        buses[DRONES[1]].subscribe(topics.CONTROL_COMMAND, ControlCommand,
                                   lambda m: seen_on_d3.append(m) if m.source == "test" else None)  # fmt: skip
        for d in DRONES:
            wait_until(lambda d=d: (m := nav[d].get()) is not None and m.ctrl_state_name == "LANDED", 30, f"{d} nav")

        with ThreadPoolExecutor(len(DRONES)) as pool:  # both take off and hold at the same time
            ups = list(pool.map(lambda d: _request(buses[d], "takeoff", 15.0), DRONES))
            assert all(r.ok for r in ups), ups
            holds = list(pool.map(lambda d: hold_here(buses[d], lambda r: None), DRONES))
            assert all(r.ok for r in holds), holds
        for d in DRONES:
            wait_until(lambda d=d: (s := status[d].get()) is not None and s.mode == "hold", 10, f"{d} in hold")

        # A command on d2's control/command reaches d2's drone (its sim's PCMD log) and never d3's.
        d2, d3 = DRONES[0], DRONES[1]
        cmd_pub = buses[d2].publisher(topics.CONTROL_COMMAND)
        n_d3_before = len(_pcmds(pcmd_logs[d3]))
        seq = 0

        def injected() -> bool:
            nonlocal seq
            seq += 1
            cmd_pub.put(ControlCommand(t_sample_ns=now_ns(), hover=False, roll=MARKER[0], pitch=MARKER[1],
                                       source="test", sequence=seq))  # fmt: skip
            return any(_is_marker(p) for p in _pcmds(pcmd_logs[d2]))

        wait_until(injected, 10, "the injected command at d2's drone", interval=0.02)
        wait_until(lambda: len(_pcmds(pcmd_logs[d3])) > n_d3_before + 30, 5, "d3's own commands at d3's drone")
        assert not [p for p in _pcmds(pcmd_logs[d3]) if _is_marker(p)], "d2's command reached d3's drone"
        assert seen_on_d3 == [], "d2's command was delivered on d3's control/command"

        # An ops request to d2 (push: simulator only; land) moves and lands d2; d3 stays put, flying, in hold.
        for q in truth.values():
            while q.get() is not None:
                pass
        ref = {d: _position(truth[d].get(timeout=1.0)) for d in DRONES}
        assert _request(buses[d2], "push", 2.0, dx=0.0, dy=0.3).ok
        moved = {d: 0.0 for d in DRONES}

        def d2_pushed() -> bool:
            for d in DRONES:
                while (m := truth[d].get()) is not None:
                    moved[d] = max(moved[d], float(np.linalg.norm(_position(m)[:2] - ref[d][:2])))
            return moved[d2] > 0.15

        wait_until(d2_pushed, 5, "d2 pushed 30 cm")
        landed = _request(buses[d2], "land", 15.0)
        assert landed.ok, landed
        d2_pushed()
        assert moved[d3] < 0.1, f"d3 moved {moved[d3]:.3f} m while d2 was pushed and landed"
        n3, s3 = nav[d3].get(), status[d3].get()
        assert n3 is not None and n3.flying and s3 is not None and s3.mode == "hold", (n3, s3)
        assert _request(buses[d3], "land", 15.0).ok

        viewer.send_signal(signal.SIGTERM)
        view_out = viewer.communicate(timeout=30)[0].decode()
        assert viewer.returncode == 0, view_out
        for d, sup in stacks.items():
            sup.send_signal(signal.SIGTERM)
            assert sup.wait(timeout=40) == 0, _out(tmp_path, d)
    finally:
        for p in [*stacks.values(), *([viewer] if viewer is not None else [])]:
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in outs:
            f.close()

    # Per drone: its own run folder, truth file and CPU report; the viewer logged both, each under its root.
    for d in DRONES:
        assert (tmp_path / d / "truth.tum").stat().st_size > 10_000, d
        assert "control" in json.loads((tmp_path / d / "cpu.json").read_text()), d
        assert f"drone id {d}" in (tmp_path / d / "run.log").read_text() and "no router of its own" in _out(tmp_path, d)
    poses = _rrd_translations(rrd)
    for d in DRONES:
        assert len(poses.get(f"/{d}/{bp.TRUTH_BODY}", [])) > 10, sorted(poses)
        assert len(poses.get(f"/{d}/{bp.FUSION_BODY}", [])) > 10, sorted(poses)
    assert not [e for e in poses if e.startswith("/world")], sorted(poses)


def _position(m: SimTruth | None) -> np.ndarray:
    assert m is not None, "no ground truth"
    p = m.T_world_body.position
    return np.array([p.x, p.y, p.z])


def _out(tmp_path: Path, drone_id: str) -> str:
    f = tmp_path / drone_id / "up.out"
    return f.read_text(errors="replace")[-6000:] if f.exists() else ""
