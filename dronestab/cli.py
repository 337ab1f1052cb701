"""`dronestab`: the one command line. Each subcommand is a thin wrapper over a service or a tool.

`dronestab --help` lists them. Services parse their own tunables from their config dataclass (units and ranges
there); the bus options (--connect, --listen, --mode, --config, --drone-id) are shared.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("dronestab")


def _add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bus (Zenoh)")
    g.add_argument("--drone-id", default="ardrone", help="key prefix dronestab/<id>/ (default: ardrone)")
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (repeatable; default tcp/127.0.0.1:7447, the router)",
    )
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    g.add_argument("--mode", choices=("client", "peer"), help="Zenoh session mode (default client)")
    g.add_argument(
        "--config",
        type=Path,
        metavar="FILE.toml",
        help="deployment file (`dronestab config`): this command's sections; flags override it "
        "(a .json5/.json file is still taken as the Zenoh config, as --zenoh-config)",
    )
    g.add_argument("--zenoh-config", type=Path, metavar="FILE.json5", help="Zenoh config file (flags override it)")
    g.add_argument("--secure", type=Path, metavar="DIR", help="secure profile: TLS + mTLS with `dronestab certs DIR`")
    g.add_argument("--identity", metavar="NAME", help="with --secure: whose certificate (default: this command's role)")


def _bus_options(args: argparse.Namespace) -> object:
    from dronestab.bus import DEFAULT_ROUTER_ENDPOINT, BusError, BusOptions
    from dronestab.security import DEFAULT_IDENTITY

    secure, identity, command = getattr(args, "secure", None), getattr(args, "identity", None), args.command
    if secure is not None:
        identity = identity or DEFAULT_IDENTITY.get(command)
        if identity is None:
            raise BusError(f"--secure: `dronestab {command}` has no role of its own: pass --identity NAME")
    elif identity is not None:
        raise BusError("--identity needs --secure DIR")
    base = _deployment(args).bus  # [bus] of --config FILE.toml (the defaults without one); flags override it
    return BusOptions(
        mode=args.mode or base.mode,
        connect=tuple(args.connect or base.connect or (DEFAULT_ROUTER_ENDPOINT,)),
        listen=tuple(args.listen or base.listen),
        config_file=_zenoh_config(args) or base.config_file,
        lease_ms=base.lease_ms,
        secure_dir=secure,
        identity=identity,
    )


def _deployment(args: argparse.Namespace) -> Any:
    """The deployment file of `--config FILE.toml` (dronestab/config.py), loaded and checked once per command;
    the defaults without one. A bad file raises ConfigErrors (every problem), before any bus is opened."""
    loaded = getattr(args, "_deployment", None)
    if loaded is None:
        from dronestab import config

        path = getattr(args, "config", None)
        if path is not None and Path(path).suffix in (".json5", ".json"):
            path = None  # the Zenoh config, by its old name (_zenoh_config)
        loaded = config.load(path).deployment if path is not None else config.Deployment()
        args._deployment = loaded
    return loaded


def _zenoh_config(args: argparse.Namespace) -> Path | None:
    """--zenoh-config FILE.json5, or --config FILE.json5 (its name before the deployment file existed)."""
    path = getattr(args, "config", None)
    legacy = path if path is not None and Path(path).suffix in (".json5", ".json") else None
    return getattr(args, "zenoh_config", None) or legacy


def _given(base: Any, **flags: Any) -> Any:
    """`base` (a config dataclass) with the command-line flags that were given (None: not given)."""
    import dataclasses

    return dataclasses.replace(base, **{k: v for k, v in flags.items() if v is not None})


def _stop_event() -> threading.Event:
    """An event set by SIGINT/SIGTERM, so services stop cleanly (and send hover as their last command)."""
    ev = threading.Event()

    def handler(signum: int, frame: object) -> None:
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev


def cmd_link(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.link.config import LinkConfig
    from services.link.service import SERVICE_NAME, run_link

    if args.mock:
        return cmd_mock_link(args)
    if args.lockstep:
        raise ValueError("--lockstep needs --mock SCENE")
    cfg: LinkConfig = _given(
        _deployment(args).link,
        drone_address=args.drone,
        navdata_port=args.navdata_port,
        at_port=args.at_port,
        video_port=args.video_port,
        video_enabled=False if args.no_video else None,
        navdata_mode=args.navdata_mode,
        command_timeout_ms=args.command_timeout_ms,
        send_rate_hz=args.send_rate_hz,
    )
    stop = _stop_event()
    with Bus.open(_bus_options(args), args.drone_id, SERVICE_NAME) as bus:  # type: ignore[arg-type]
        return run_link(cfg, bus, duration_s=args.duration, stop=stop)


def cmd_mock_link(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.link.config import LinkConfig
    from services.link.mock import SERVICE_NAME, MockOptions, run_mock_link

    cfg: LinkConfig = _given(
        _deployment(args).link,
        video_enabled=False if args.no_video else None,
        navdata_mode=args.navdata_mode,
        command_timeout_ms=args.command_timeout_ms,
        send_rate_hz=args.send_rate_hz,
    )
    opts = MockOptions(
        scene=args.mock,
        seed=args.seed,
        wind_mean_mps=args.wind,
        scenario=args.scenario,
        truth_file=args.truth_file,
        oracle_vision=args.oracle_vision,
        lockstep=args.lockstep,
        speed=args.speed,
    )
    stop = _stop_event()
    with Bus.open(_bus_options(args), args.drone_id, SERVICE_NAME) as bus:  # type: ignore[arg-type]
        return run_mock_link(opts, cfg, bus, duration_s=args.duration, stop=stop)


def cmd_link_inspect(args: argparse.Namespace) -> int:
    from services.link.inspect import inspect_file

    return inspect_file(args.file)


def cmd_sim(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.sim.service import SERVICE_NAME, SimOptions, run_sim

    opts: SimOptions = _given(
        _deployment(args).sim,
        scene=args.scene,
        address=args.address,
        seed=args.seed,
        wind_mean_mps=args.wind,
        scenario=args.scenario,
        truth_file=args.truth_file,
        video=False if args.no_video else None,
        network_jitter_s=None if args.jitter_ms is None else args.jitter_ms / 1000.0,
        navdata_loss=args.navdata_loss,
        at_loss=args.at_loss,
        oracle_vision=True if args.oracle_vision else None,
        battery_pct=args.battery,
        fault_log=args.fault_log,
    )
    stop = _stop_event()
    with Bus.open(_bus_options(args), args.drone_id, SERVICE_NAME) as bus:  # type: ignore[arg-type]
        return run_sim(opts, bus, args.duration, stop)


def cmd_control(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.control.config import ControlConfig
    from services.control.service import SERVICE_NAME, run_control

    base: ControlConfig = _deployment(args).control
    safety = _given(
        base.safety,
        require_map=False if args.no_require_map else None,
        geofence_radius_m=args.geofence_radius,
        geofence_altitude_m=args.geofence_altitude,
    )
    cfg: ControlConfig = _given(base, rate_hz=args.rate_hz, safety=safety)
    stop = _stop_event()
    with Bus.open(_bus_options(args), args.drone_id, SERVICE_NAME) as bus:  # type: ignore[arg-type]
        return int(run_control(cfg, bus, duration_s=args.duration, stop=stop, resume_file=args.resume_file))


def cmd_tune(args: argparse.Namespace) -> int:
    from services.control.config import ControlConfig
    from services.control.tune import run_tune

    return int(
        run_tune(ControlConfig(), sys.stdout, delay_s=args.delay, order=args.pade, png=args.png, json_path=args.json)
    )


def cmd_ctl(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.ops import ctl

    values = list(args.values)
    if args.verb != "status":
        try:
            ctl.build_request(args.verb, values, args.timeout)
        except ValueError as exc:
            print(f"dronestab ctl {args.verb}: {exc}", file=sys.stderr)
            return 2
    with Bus.open(_bus_options(args), args.drone_id, f"ctl-{os.getpid()}", wait_s=3.0) as bus:  # type: ignore[arg-type]
        if args.verb == "status":
            return ctl.status(bus, sys.stdout)
        return ctl.send(bus, args.verb, values, args.timeout, sys.stdout)


def cmd_up(args: argparse.Namespace) -> int:
    from services.supervisor.supervisor import ServiceSpec, Supervisor, dronestab_argv

    # --connect without --listen: join that router (one `dronestab router` for several drones), start none here.
    listen = tuple(args.listen or (() if args.connect else ("tcp/127.0.0.1:7447",)))
    connect = tuple(args.connect or listen)
    specs: list[ServiceSpec] = []
    if args.fake_drone:
        address = "127.0.0.1"
        specs.append(ServiceSpec("fakedrone", (sys.executable, "-m", "services.link.fakedrone", "--address", address)))
    elif args.sim:
        address = args.sim_address
        specs.append(ServiceSpec("sim", dronestab_argv("sim", "--scene", args.sim, "--address", address)))
    else:
        address = args.drone
    run_dir = args.run_dir or Path("out/runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{args.drone_id}"
    if args.sim:
        sim_argv = [*list(specs[-1].argv), "--seed", str(args.seed), "--truth-file", str(run_dir / "truth.tum")]
        if args.oracle_vision:
            sim_argv.append("--oracle-vision")
        if args.no_video:
            sim_argv.append("--no-video")
        specs[-1] = ServiceSpec("sim", tuple(sim_argv))
    link_argv = ["link", "--drone", address]
    if not args.fake_drone:
        link_argv += ["--navdata-mode", "full"]  # 200 Hz navdata for the filter
    if args.no_video:
        link_argv.append("--no-video")
    specs.append(ServiceSpec("link", dronestab_argv(*link_argv)))
    if not args.fake_drone:
        if not args.oracle_vision:  # a killed vision's successor resumes the map's checkpoint (vision/checkpoint.py)
            vision_map = str(run_dir / "vision-map.npz")
            # ... and starts from a warm spare (imports done): about a second and a half less of a visual outage
            specs.append(ServiceSpec("vision", dronestab_argv("vision", "--resume-file", vision_map), standby=True))
        # A killed fusion's successor resumes from its estimate (services/fusion/resume.py).
        fusion_resume = str(run_dir / "fusion-resume.json")
        specs.append(ServiceSpec("fusion", dronestab_argv("fusion", "--resume-file", fusion_resume)))
        # A killed control's successor resumes its hold from this note (services/control/resume.py).
        resume = str(run_dir / "control-resume.json")
        specs.append(ServiceSpec("control", dronestab_argv("control", "--resume-file", resume)))
    if args.record:
        specs.append(ServiceSpec("viewer", dronestab_argv("view", "--save", str(args.record))))
    if args.mcap:
        specs.append(ServiceSpec("recorder", dronestab_argv("record", str(args.mcap))))
    if args.mission:
        mission_argv = ["mission", args.mission, "--out", str(run_dir), "--push", str(args.push)]
        if args.hold is not None:
            mission_argv += ["--hold-s", str(args.hold)]
        specs.append(ServiceSpec("mission", dronestab_argv(*mission_argv), restart=False, ends_run=True))
    if args.config is not None:  # checked here (every error, before anything starts), then read by every service
        _deployment(args)
        specs = [_with_config(spec, args.config) for spec in specs]
    sup = Supervisor(specs, router_listen=listen, connect=connect, drone_id=args.drone_id, run_dir=run_dir,
                     secure_dir=args.secure)  # fmt: skip

    def handler(signum: int, frame: object) -> None:
        sup.stop_requested.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return sup.run(duration_s=args.duration)


def _with_config(spec: Any, path: Path) -> Any:
    """A supervisor ServiceSpec of a dronestab command with `--config FILE` added (other commands unchanged)."""
    import dataclasses

    from services.supervisor.supervisor import dronestab_argv

    prefix = dronestab_argv()
    if tuple(spec.argv[: len(prefix)]) != prefix:
        return spec
    return dataclasses.replace(spec, argv=(*spec.argv, "--config", str(Path(path).resolve())))


def cmd_config(args: argparse.Namespace) -> int:
    from dronestab import config

    if args.config_command == "check":
        problems = config.check(args.file)
        for line in problems:
            print(line, file=sys.stderr)
        if problems:
            print(f"{args.file}: {len(problems)} problem(s)", file=sys.stderr)
            return 1
        print(f"{args.file}: ok")
        return 0
    if args.config_command == "init":
        if args.file.exists() and not args.force:
            print(f"dronestab config init: {args.file} exists (--force to overwrite)", file=sys.stderr)
            return 2
        args.file.parent.mkdir(parents=True, exist_ok=True)
        args.file.write_text(config.render())
        print(f"wrote {args.file}: every tunable with its default, unit and range")
        return 0
    try:
        loaded = config.load(args.file, args.set or ())
    except ValueError as exc:  # ConfigErrors: every problem, one per line
        for line in str(exc).splitlines():
            print(line, file=sys.stderr)
        return 1
    sys.stdout.write(config.show_json(loaded) if args.json else config.show_text(loaded))
    return 0


def cmd_mission(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.ops.mission import MissionOptions, run_mission

    try:
        opts = MissionOptions(args.name, push_m=args.push, hold_s=args.hold_s, out=args.out)
    except ValueError as e:
        print(f"dronestab mission: {e}", file=sys.stderr)
        return 2
    bus = Bus.open(_bus_options(args), args.drone_id, "mission", wait_s=30.0)  # type: ignore[arg-type]
    try:
        return 0 if run_mission(bus, opts, sys.stdout).ok else 1
    finally:
        bus.close()


def cmd_teleop(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.ops.teleop import TeleopConfig, run_in_terminal

    if not sys.stdin.isatty():
        print("dronestab teleop: needs an interactive terminal", file=sys.stderr)
        return 2
    cfg = TeleopConfig(tilt_fraction=args.tilt)
    with Bus.open(_bus_options(args), args.drone_id, "teleop", wait_s=5.0) as bus:  # type: ignore[arg-type]
        return run_in_terminal(bus, cfg)


def cmd_eval(args: argparse.Namespace) -> int:
    from services.eval import hold

    return int(hold.main_args(args))


def cmd_eval_faults(args: argparse.Namespace) -> int:
    from services.eval import faults

    return int(faults.main_args(args))


def cmd_eval_soak(args: argparse.Namespace) -> int:
    from services.eval import soak

    return int(soak.main_args(args))


def cmd_eval_record_check(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.recorder.counts import run_record_check

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with Bus.open(_bus_options(args), args.drone_id, "record-check", wait_s=10.0) as bus:  # type: ignore[arg-type]
        return run_record_check(args.mcap, bus, sys.stdout, args.duration, stop)


def cmd_fusion(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.fusion.config import FusionConfig
    from services.fusion.service import SERVICE_NAME, run_fusion

    base: FusionConfig = _deployment(args).fusion  # [fusion] of --config; --fusion-config FILE.toml over it
    cfg = FusionConfig.from_toml(args.fusion_config, base) if args.fusion_config else base
    stop = _stop_event()
    with Bus.open(_bus_options(args), args.drone_id, SERVICE_NAME) as bus:  # type: ignore[arg-type]
        return run_fusion(cfg, bus, duration_s=args.duration, stop=stop, resume_file=args.resume_file)


def cmd_vision(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.vision.service import SERVICE_NAME, mapper_argv_for, run_vision

    opts = _bus_options(args)
    try:
        camera = _vision_camera(args)
    except (OSError, ValueError) as e:
        print(f"dronestab vision: {e}", file=sys.stderr)
        return 2
    mapper = None if args.no_mapper else mapper_argv_for(tuple(args.connect or ()), args.drone_id, args.resume_file)
    if mapper is not None and args.secure is not None:  # the mapper joins the bus as this process did
        mapper += ["--secure", str(args.secure), *(["--identity", args.identity] if args.identity else [])]
    if mapper is not None and args.camera is not None:
        mapper += ["--camera", str(args.camera), "--camera-model", args.camera_model]
    if mapper is not None and args.config is not None:  # the mapper reads the same deployment file
        mapper += ["--config", str(args.config)]
    if mapper is not None and args.zenoh_config is not None:
        mapper += ["--zenoh-config", str(args.zenoh_config)]
    tracker = _deployment(args).tracker
    if args.standby and not _standby_until_go():
        return 0
    from dronestab.priority import lower_priority

    for line in lower_priority(tracker.process_nice):  # before the bus's threads and the mapper (they inherit it)
        print(f"vision: {line}", file=sys.stderr, flush=True)
    stop = _stop_event()
    with Bus.open(opts, args.drone_id, SERVICE_NAME) as bus:  # type: ignore[arg-type]
        return run_vision(bus, duration_s=args.duration, stop=stop, mapper_argv=mapper, camera=camera,
                          tracker_config=tracker, resume_file=args.resume_file)  # fmt: skip


def _standby_until_go() -> bool:
    """`--standby`: the supervisor's warm spare (services/supervisor/supervisor.py ServiceSpec.standby) has done its
    imports and waits on stdin, off the bus, until the running service exits: True on "go", False at EOF (stop)."""
    import services.link.video_decode  # noqa: F401  (PyAV: the decoder the service builds first)
    from services.vision import service

    if sys.stdin.readline().strip() != "go":
        return False
    service.took_over()
    return True


def _vision_camera(args: argparse.Namespace) -> object:
    """The front camera: `--camera FILE` (a `dronestab vision calibrate` file), else [vision.camera] of the
    deployment file (by default the AR.Drone 2's FOV calibration)."""
    if args.camera is None:
        return _deployment(args).camera.build()
    from services.vision.calibrate import load_calibration

    return load_calibration(args.camera, fov=args.camera_model == "fov")


def cmd_vision_mapper(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.vision.service import MAPPER_NAME, run_mapper

    try:
        camera = _vision_camera(args)
    except (OSError, ValueError) as e:
        print(f"dronestab vision mapper: {e}", file=sys.stderr)
        return 2
    stop = _stop_event()
    with Bus.open(_bus_options(args), args.drone_id, MAPPER_NAME) as bus:  # type: ignore[arg-type]
        d = _deployment(args)
        return run_mapper(
            bus,
            duration_s=args.duration,
            stop=stop,
            watch_parent=args.watch_parent,
            camera=camera,
            mapper_config=d.mapper,
            init_config=d.vision_init,
            resume_file=args.resume_file,
        )


def cmd_vision_calibrate(args: argparse.Namespace) -> int:
    from services.vision.calibrate import run

    return run(
        args.images,
        args.board,
        args.square_m,
        args.out,
        model=args.model,
        show_residuals=args.show_residuals,
        min_boards=args.min_boards,
    )


def cmd_fusion_identify(args: argparse.Namespace) -> int:
    from services.fusion.config import FusionConfig
    from services.fusion.identify import run

    cfg = FusionConfig.from_toml(args.fusion_config) if args.fusion_config else None
    return run(args.log, args.toml, sys.stdout, cfg)


def cmd_router(args: argparse.Namespace) -> int:
    from dronestab.bus import open_router

    stop = _stop_event()
    listen = tuple(args.listen or ("tcp/127.0.0.1:7447",))
    with open_router(listen, secure_dir=args.secure):
        how = f" (TLS, mTLS, access control; certificates in {args.secure})" if args.secure else ""
        log.info("router listening on %s%s", ", ".join(listen), how)
        while not stop.wait(1.0):
            pass
    return 0


def cmd_certs(args: argparse.Namespace) -> int:
    from dronestab.certs import DEFAULT_SERVICES, CertError, make_certs

    try:
        files = make_certs(args.dir, tuple(args.services or DEFAULT_SERVICES), args.operators, args.days, args.force)
    except CertError as e:
        print(f"dronestab certs: {e}", file=sys.stderr)
        return 2
    names = sorted(f.stem for f in files if f.suffix == ".crt" and f.stem != "ca")
    print(f"wrote a CA and {len(names)} identities to {args.dir}: {', '.join(names)}")
    print(f"keep {args.dir / 'ca.key'} offline once done; run `dronestab router --secure {args.dir}`")
    return 0


def cmd_schemas_export(args: argparse.Namespace) -> int:
    from schemas.export import export_all

    for path in export_all(args.dir):
        print(path)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    argv = ["--quick"] if args.quick else []
    if args.json:
        argv += ["--json", str(args.json)]
    if args.what == "link":
        from dronestab.bench import link as link

        return int(link.main(argv))
    if args.what == "sim":
        from dronestab.bench import sim as sim_bench

        return int(sim_bench.main(argv))
    if args.what == "fusion":
        from services.fusion import bench as fusion_bench

        return int(fusion_bench.main(argv))
    if args.what == "flood":
        from dronestab.bench import flood as flood_bench

        argv += ["--rate", str(args.rate), "--seconds", str(args.seconds), "--processes", str(args.processes)]
        return int(flood_bench.main(argv))
    if args.what == "vision":
        from dronestab.bench import vision as vision_bench

        if args.frames is not None:
            argv += ["--frames", str(args.frames)]
        if args.peer is not None:
            argv += ["--peer", args.peer]
        if args.flight:
            argv += ["--flight", str(args.flight)]
        if args.hover:
            argv += ["--hover", str(args.hover)]
        return int(vision_bench.main(argv))
    raise SystemExit(f"unknown benchmark {args.what}")


def cmd_docs(args: argparse.Namespace) -> int:
    from dronestab.docgen.build import main as docs_main

    return docs_main(args.check, sys.stdout)


def cmd_view(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.viewer.bridge import SERVICE_NAME, Sinks, ViewerConfig, run_viewer

    sinks = Sinks(
        save=args.save,
        serve=args.serve,
        serve_port=args.serve_port,
        spawn=args.spawn,
        web=args.web,
        web_port=args.web_port,
    )
    cfg = ViewerConfig(video=args.video)
    ids: list[str] = args.drone_id or []
    if args.all and ids:
        raise ValueError("--all logs every drone on the bus: give it or --drone-id, not both")
    stop = _stop_event()
    home = ids[0] if ids else "ardrone"  # with --all the viewer's own token sits under the default id (as `record`)
    with Bus.open(_bus_options(args), home, SERVICE_NAME) as bus:  # type: ignore[arg-type]
        if len(ids) <= 1 and not args.all:  # one drone: its paths as they are (`world/...`)
            return run_viewer(bus, sinks, cfg, duration_s=args.duration, stop=stop)
        from services.viewer.drones import run_drones_viewer

        return run_drones_viewer(bus, None if args.all else ids, sinks, cfg, duration_s=args.duration, stop=stop)


def cmd_demo(args: argparse.Namespace) -> int:
    from dronestab.demo import run_demo

    scene = None if args.fake_drone else args.scene
    return int(run_demo(args.out, args.duration, scene=scene, address=args.address, seed=args.seed, push_m=args.push))


def cmd_record(args: argparse.Namespace) -> int:
    if args.info:
        from services.recorder.replay import info

        return info(args.file, sys.stdout)
    from services.recorder.record import RecorderConfig, run_record

    cfg = RecorderConfig(
        path=args.file,
        drone_id=None if args.all_drones else args.drone_id,
        only=tuple(args.only or ()),
        duration_s=args.duration,
    )
    stop = _stop_event()
    return run_record(cfg, _bus_options(args), stop, sys.stdout)  # type: ignore[arg-type]


def cmd_replay(args: argparse.Namespace) -> int:
    from services.recorder.replay import ReplayConfig, run_replay

    cfg = ReplayConfig(
        path=args.file,
        speed=args.speed,
        only=tuple(args.only or ()),
        drone_id=args.drone_id,
        wait_subscribers_s=args.wait_subscribers,
    )
    stop = _stop_event()
    return run_replay(cfg, _bus_options(args), stop, sys.stdout)  # type: ignore[arg-type]


def cmd_bus(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.ops import buscli, businfo

    try:
        if args.verb == "schema":
            return buscli.run_schema(args.type, sys.stdout)
        if args.verb == "list":
            drone_id, key = args.drone_id, "**"
        else:
            drone_id, key = businfo.resolve_key(args.key, args.drone_id)
    except businfo.BusInfoError as e:
        print(f"dronestab bus {args.verb}: {e}", file=sys.stderr)
        return 2
    stop = _stop_event()
    with Bus.open(_bus_options(args), drone_id, f"bus-{os.getpid()}", wait_s=3.0) as bus:  # type: ignore[arg-type]
        if args.verb == "list":
            return buscli.run_list(bus, args.window or businfo.DEFAULT_LIST_WINDOW_S, sys.stdout)
        if args.verb == "hz":
            return buscli.run_hz(bus, key, sys.stdout, window_s=args.window or businfo.DEFAULT_HZ_WINDOW_S,
                                 reports=args.count, duration_s=args.duration, stop=stop)  # fmt: skip
        count = 1 if args.once else args.count
        timeout = args.timeout if args.timeout is not None else (10.0 if count is not None else None)
        return buscli.run_echo(bus, key, sys.stdout, as_json=args.json, count=count, timeout_s=timeout,
                               max_items=args.max_items, stop=stop)  # fmt: skip


def cmd_alive(args: argparse.Namespace) -> int:
    from dronestab.bus import Bus
    from services.ops import buscli

    stop = _stop_event()
    with Bus.open(_bus_options(args), args.drone_id, f"alive-{os.getpid()}", wait_s=3.0) as bus:  # type: ignore[arg-type]
        return buscli.run_alive(bus, sys.stdout, watch_s=args.watch, stop=stop)


def _add_bus_introspection(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """`dronestab bus list|echo|hz|schema` and `dronestab alive` (services/ops/buscli.py, businfo.py)."""
    bus_p = sub.add_parser("bus", help="bus introspection, like rostopic: list, echo, hz, schema")
    verbs = bus_p.add_subparsers(dest="verb", metavar="VERB", required=True)
    lst = verbs.add_parser("list", help="every live key: type, publisher, rate, data age, message size")
    lst.add_argument("--window", type=float, metavar="S", help="[s] how long to listen (default 2)")
    echo = verbs.add_parser("echo", help="decoded messages as text or JSON lines (big byte/array fields summarised)")
    echo.add_argument("key", metavar="KEY", help="e.g. link/navdata (wildcards: 'link/*')")
    echo.add_argument("--once", action="store_true", help="print one message and exit")
    echo.add_argument("--count", type=int, metavar="N", help="print N messages and exit")
    echo.add_argument("--json", action="store_true", help='one JSON object per line: {"key","type","t_recv_ns","msg"}')
    echo.add_argument("--timeout", type=float, metavar="S", help="[s] fail if none arrives (10 with --once)")
    echo.add_argument("--max-items", type=int, default=16, metavar="N", help="summarise longer lists (16)")
    hz = verbs.add_parser("hz", help="rate, jitter (inter-arrival std/max) and data age (now - t_sample), every second")
    hz.add_argument("key", metavar="KEY", help="e.g. link/navdata (wildcards: 'link/*')")
    hz.add_argument("--window", type=float, metavar="S", help="[s] sliding window of the statistics (default 5)")
    hz.add_argument("--count", type=int, metavar="N", help="stop after N reports")
    hz.add_argument("--duration", type=float, metavar="S", help="[s] stop after this long")
    sch = verbs.add_parser("schema", help="a message definition: fields, types, units, frames, ranges (no bus)")
    sch.add_argument("type", metavar="TYPE", help="message type (FusionState) or key (fusion/state)")
    for vp in (lst, echo, hz, sch):
        _add_bus_args(vp)
        vp.set_defaults(func=cmd_bus)
    alive = sub.add_parser("alive", help="which services are up (liveliness tokens), since when, restarts seen")
    alive.add_argument("--watch", type=float, default=0.0, metavar="S", help="[s] follow the tokens this long")
    _add_bus_args(alive)
    alive.set_defaults(func=cmd_alive)


def build_parser() -> argparse.ArgumentParser:
    from services.ops.mission import MISSIONS

    p = argparse.ArgumentParser(prog="dronestab", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    link = sub.add_parser("link", help="the AR.Drone 2 link service (AT, navdata, video) / inspect captures")
    link.add_argument("--drone", help="drone IPv4 address (default 192.168.1.1)")
    link.add_argument("--navdata-port", type=int, help="UDP (default 5554)")
    link.add_argument("--at-port", type=int, help="UDP (default 5556)")
    link.add_argument("--video-port", type=int, help="TCP (default 5555)")
    link.add_argument("--no-video", action="store_true", help="do not open the TCP video stream")
    link.add_argument(
        "--navdata-mode", choices=("demo", "full"), help="demo ~15 Hz (default) or full ~200 Hz with raw sensors"
    )
    link.add_argument(
        "--command-timeout-ms",
        type=float,
        help="[ms] an older control/command becomes hover (default 150)",
    )
    link.add_argument("--send-rate-hz", type=float, help="[Hz] AT sender rate (default 30)")
    link.add_argument("--duration", type=float, help="[s] stop after this long")
    mock = link.add_argument_group("mock link (the simulator in this process, no sockets: for integration tests)")
    mock.add_argument("--mock", metavar="SCENE", help="fly an in-process simulated drone in SCENE (e.g. college-room)")
    mock.add_argument("--lockstep", action="store_true", help="simulation time in fixed ticks, paced by --speed")
    mock.add_argument(
        "--speed", type=float, default=1.0, help="lock-step sim seconds per wall second, 0 = unpaced (default 1)"
    )
    mock.add_argument("--seed", type=int, default=0, help="seed of every random process of the simulator")
    mock.add_argument("--wind", type=float, metavar="SPEED", help="[m/s] mean wind speed instead of the scene's")
    mock.add_argument("--scenario", type=Path, metavar="FILE.toml", help="timed pushes, wind changes, camera faults")
    mock.add_argument("--truth-file", type=Path, metavar="FILE.tum", help="ground truth at every physics step (TUM)")
    mock.add_argument("--oracle-vision", action="store_true", help="also publish the simulator's stand-in vision/pose")
    _add_bus_args(link)
    link.set_defaults(func=cmd_link)
    link_sub = link.add_subparsers(dest="link_command", metavar="SUBCOMMAND")
    insp = link_sub.add_parser("inspect", help="decode a navdata capture or PaVE stream file to JSON lines")
    insp.add_argument("file", type=Path)
    insp.set_defaults(func=cmd_link_inspect)

    sim = sub.add_parser("sim", help="the simulated AR.Drone 2 (same wire protocol, on a loopback address)")
    sim.add_argument("--scene", help="built-in scene name or a scene file (.toml; default college-room)")
    sim.add_argument("--address", help="loopback address to serve on (127.0.0.N for drone N; default 127.0.0.1)")
    sim.add_argument("--seed", type=int, help="seed of every random process (default 0)")
    sim.add_argument("--wind", type=float, metavar="SPEED", help="[m/s] mean wind speed instead of the scene's")
    sim.add_argument("--scenario", type=Path, metavar="FILE.toml", help="timed pushes, wind changes, camera faults")
    sim.add_argument("--truth-file", type=Path, metavar="FILE.tum", help="ground truth at every physics step (TUM)")
    sim.add_argument("--no-video", action="store_true", help="do not render or serve the front camera")
    sim.add_argument("--jitter-ms", type=float, help="[ms] extra random network delay, mean (0-500)")
    sim.add_argument("--navdata-loss", type=float, help="fraction of navdata packets lost (0-1)")
    sim.add_argument("--at-loss", type=float, help="fraction of AT datagrams lost (0-1)")
    sim.add_argument("--battery", type=float, metavar="PCT", help="[%%] battery charge at boot (default full)")
    sim.add_argument("--fault-log", type=Path, metavar="FILE.jsonl", help="faults and every PCMD received (JSON lines)")
    sim.add_argument(
        "--oracle-vision",
        action="store_true",
        help="publish a stand-in vision/pose from ground truth, degraded (source: oracle)",
    )
    sim.add_argument("--duration", type=float, help="[s] stop after this long")
    _add_bus_args(sim)
    sim.set_defaults(func=cmd_sim)

    control = sub.add_parser("control", help="the control service: hold, goto, map-initialisation manoeuvre (PID)")
    control.add_argument("--rate-hz", type=float, help="[Hz] control rate, 5-100 (default 50)")
    control.add_argument(
        "--no-require-map", action="store_true", help="allow hold/goto on navdata alone (before ops/init)"
    )
    control.add_argument("--geofence-radius", type=float, help="[m] from the world origin (default 3)")
    control.add_argument("--geofence-altitude", type=float, help="[m] above the floor (default 2.5)")
    control.add_argument("--duration", type=float, help="[s] stop after this long")
    control.add_argument("--resume-file", type=Path, metavar="FILE.json",
                         help="keep a note of the hold here; a restarted control resumes a fresh one")  # fmt: skip
    _add_bus_args(control)
    control.set_defaults(func=cmd_control)

    tune = sub.add_parser("tune", help="control loop analysis (python-control): margins, step response, plot")
    tune.add_argument("--png", type=Path, metavar="OUT.png", help="write the Bode + step plot here")
    tune.add_argument("--json", type=Path, metavar="OUT.json", help="write the numbers here")
    tune.add_argument("--delay", type=float, help="[s] measurement-to-actuation delay without prediction (default 0.2)")
    tune.add_argument("--pade", type=int, default=5, help="Pade order of the delay, 3-8 (default 5)")
    tune.set_defaults(func=cmd_tune)

    fus = sub.add_parser("fusion", help="the EKF service (navdata + visual pose → fusion/state) / identify the model")
    fus.add_argument("--fusion-config", type=Path, metavar="FILE.toml", help="[fusion] tunables (FusionConfig)")
    fus.add_argument("--duration", type=float, help="[s] stop after this long")
    fus.add_argument("--resume-file", type=Path, metavar="FILE.json",
                     help="keep a note of the estimate here; a restarted fusion resumes from a fresh one")  # fmt: skip
    _add_bus_args(fus)
    fus.set_defaults(func=cmd_fusion)
    fus_sub = fus.add_subparsers(dest="fusion_command", metavar="SUBCOMMAND")
    ident = fus_sub.add_parser("identify", help="least-squares model constants from a log (MCAP or JSONL)")
    ident.add_argument("log", type=Path, metavar="LOG", help="MCAP recording or JSONL with navdata + commands")
    ident.add_argument("--toml", type=Path, metavar="OUT.toml", help="also write the [fusion] snippet here")
    ident.add_argument("--fusion-config", type=Path, metavar="FILE.toml", help="command scaling to assume")
    ident.set_defaults(func=cmd_fusion_identify)

    vis = sub.add_parser("vision", help="the visual tracker (and the mapper process it starts): video → vision/pose")
    vis.add_argument("--duration", type=float, help="[s] stop after this long")
    vis.add_argument("--no-mapper", action="store_true", help="do not start the mapper process (run it yourself)")
    vis.add_argument("--resume-file", type=Path, metavar="FILE.npz",
                     help="the map's checkpoint (the mapper writes it); a restarted vision resumes it")  # fmt: skip
    vis.add_argument("--standby", action="store_true",
                     help="a warm spare (up keeps one): import, wait for 'go' on stdin, then join the bus")  # fmt: skip
    for vp in (vis,):
        vp.add_argument("--camera", type=Path, metavar="FILE.yaml", help="calibration (`vision calibrate`)")
        vp.add_argument("--camera-model", choices=("fov", "radtan"), default="fov", help="which model of --camera")
    _add_bus_args(vis)
    vis.set_defaults(func=cmd_vision)
    vis_sub = vis.add_subparsers(dest="vision_command", metavar="SUBCOMMAND")
    vmap = vis_sub.add_parser("mapper", help="the mapper process: keyframes → map, bundle adjustment in GTSAM")
    vmap.add_argument("--duration", type=float, help="[s] stop after this long")
    vmap.add_argument("--watch-parent", action="store_true", help="exit when the process that started it exits")
    vmap.add_argument("--resume-file", type=Path, metavar="FILE.npz",
                      help="start from the map's checkpoint here if fresh, and keep writing it")  # fmt: skip
    vmap.add_argument("--camera", type=Path, metavar="FILE.yaml", help="calibration (`vision calibrate`)")
    vmap.add_argument("--camera-model", choices=("fov", "radtan"), default="fov", help="which model of --camera")
    _add_bus_args(vmap)
    vmap.set_defaults(func=cmd_vision_mapper)
    vcal = vis_sub.add_parser(
        "calibrate", help="chessboard camera calibration → EuRoC-style sensor.yaml (pinhole radtan, optionally FOV)"
    )
    vcal.add_argument("images", nargs="+", metavar="IMAGES", help="images of the chessboard (all of one size)")
    vcal.add_argument("--board", required=True, metavar="COLSxROWS", help="inner corners, e.g. 9x6 for 10 x 7 squares")
    vcal.add_argument("--square-m", type=float, required=True, metavar="M", help="[m] side of one square")
    vcal.add_argument("--out", type=Path, required=True, metavar="FILE.yaml", help="calibration file to write")
    vcal.add_argument(
        "--model", choices=("radtan", "fov"), default="radtan", help="fov: also fit PTAM's ATAN/FOV model"
    )
    vcal.add_argument("--show-residuals", action="store_true", help="print residuals per image region, worst corners")
    vcal.add_argument("--min-boards", type=int, default=4, metavar="N", help="fail with fewer boards found (default 4)")
    vcal.set_defaults(func=cmd_vision_calibrate)

    ctl_p = sub.add_parser("ctl", help="operator requests: takeoff, land, emergency, trim, goto, status, ...")
    ctl_p.add_argument(
        "verb",
        choices=("takeoff", "land", "emergency", "trim", "calibrate_magneto", "init", "keyframe", "hold", "goto",
                 "push", "camera", "fault", "status"),
    )  # fmt: skip
    ctl_p.add_argument("values", nargs="*", help="goto X Y Z YAW_DEG | push DX DY | camera normal|covered|frozen | "
                                                 "fault NAME DURATION_S [VALUE] | fault battery PCT")  # fmt: skip
    ctl_p.add_argument("--timeout", type=float, default=10.0, help="[s] how long the service may take (default 10)")
    _add_bus_args(ctl_p)
    ctl_p.set_defaults(func=cmd_ctl)

    up = sub.add_parser("up", help="the supervisor: start every service as its own process, watch, restart")
    target = up.add_mutually_exclusive_group()
    target.add_argument("--sim", metavar="SCENE", help="fly the simulator in SCENE (e.g. college-room)")
    target.add_argument("--drone", default="192.168.1.1", help="fly the real drone at this address")
    target.add_argument("--fake-drone", action="store_true", help="the scripted fake drone (protocol tests)")
    up.add_argument("--sim-address", "--address", default="127.0.0.1",
                    help="loopback address of the simulated drone (127.0.0.N for drone N)")  # fmt: skip
    up.add_argument("--record", type=Path, metavar="FILE.rrd", help="also record a rerun recording")
    up.add_argument("--mcap", type=Path, metavar="FILE.mcap", help="also record every bus message to MCAP")
    up.add_argument("--duration", type=float, help="[s] land and stop after this long")
    up.add_argument("--drone-id", default="ardrone", help="key prefix dronestab/<id>/")
    up.add_argument("--listen", action="append", metavar="ENDPOINT", help="router endpoint (tcp/127.0.0.1:7447)")
    up.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="endpoint the services connect to; alone (no --listen): join that router")  # fmt: skip
    up.add_argument("--run-dir", type=Path, help="where run.log goes (default out/runs/<time>-<drone id>)")
    up.add_argument("--secure", type=Path, metavar="DIR", help="secure bus: TLS + mTLS + access control, each "
                    "service with its role's certificate from `dronestab certs DIR`")  # fmt: skip
    up.add_argument("--seed", type=int, default=0, help="simulator seed (with --sim)")
    up.add_argument(
        "--oracle-vision",
        action="store_true",
        help="the simulator's stand-in vision/pose (with --sim; not the product)",
    )
    up.add_argument("--no-video", action="store_true", help="no front camera: sim renders none, link opens none "
                    "(with --oracle-vision: the cheap stack)")  # fmt: skip
    up.add_argument("--mission", choices=MISSIONS, help="fly a scripted mission; the run ends when it does")
    up.add_argument("--push", type=float, default=0.2, help="[m] the mission's sideways push (simulator)")
    up.add_argument("--hold", type=float, help="[s] how long the mission holds (default 20)")
    up.add_argument("--config", type=Path, metavar="FILE.toml", help="deployment file, passed to every service")
    up.set_defaults(func=cmd_up)

    cfg_p = sub.add_parser("config", help="the deployment file: show the effective tunables, check a file, write one")
    cfg_sub = cfg_p.add_subparsers(dest="config_command", metavar="SUBCOMMAND", required=True)
    show = cfg_sub.add_parser("show", help="every tunable: effective value, unit, range, source (default/file/--set)")
    show.add_argument("--file", type=Path, metavar="FILE.toml", help="deployment file (default: none, the defaults)")
    show.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one value (repeatable)")
    show.add_argument("--json", action="store_true", help="JSON instead of text")
    show.set_defaults(func=cmd_config)
    chk = cfg_sub.add_parser("check", help="validate a deployment file: 'ok' (exit 0) or every problem (exit 1)")
    chk.add_argument("file", type=Path, metavar="FILE.toml")
    chk.set_defaults(func=cmd_config)
    ini = cfg_sub.add_parser("init", help="write a deployment file with every default, units and ranges as comments")
    ini.add_argument("file", type=Path, metavar="FILE.toml")
    ini.add_argument("--force", action="store_true", help="overwrite an existing file")
    ini.set_defaults(func=cmd_config)

    mis = sub.add_parser("mission", help="fly a scripted mission over the bus (take off, hold, push, land)")
    mis.add_argument("name", choices=MISSIONS)
    mis.add_argument("--push", type=float, default=0.2, help="[m] sideways push (simulator only)")
    mis.add_argument("--hold-s", type=float, default=20.0, help="[s] hold after the push (default 20)")
    mis.add_argument("--out", type=Path, help="write summary.json here")
    _add_bus_args(mis)
    mis.set_defaults(func=cmd_mission)

    tele = sub.add_parser("teleop", help="fly with the keyboard (30 Hz commands, hover when no key is held)")
    tele.add_argument("--tilt", type=float, default=0.3, help="tilt command while a key is held, fraction (0-1)")
    _add_bus_args(tele)
    tele.set_defaults(func=cmd_teleop)

    ev = sub.add_parser("eval", help="evaluations on the simulator against ground truth")
    ev_sub = ev.add_subparsers(dest="eval_command", metavar="SUBCOMMAND", required=True)
    hold_p = ev_sub.add_parser("hold", help="the paper's experiment: hold, push 20 cm, measure 20 s later")
    hold_p.add_argument("--scene", default="college-room")
    hold_p.add_argument("--mode", action="append", choices=("onboard", "navdata", "oracle", "vision"),
                        help="repeatable; default onboard, navdata, oracle")  # fmt: skip
    hold_p.add_argument("--push", type=float, default=0.2, help="[m] sideways push (default 0.2)")
    hold_p.add_argument("--duration", type=float, default=20.0, help="[s] measured after the push (default 20)")
    hold_p.add_argument("--seeds", type=int, default=5, help="number of seeds (0..N-1)")
    hold_p.add_argument("--video", action="store_true", help="render the camera even when no mode needs it")
    hold_p.add_argument("--json", type=Path, default=Path("out/eval/hold.json"))
    hold_p.add_argument("--plot", type=Path, help="PNG of the tracks and errors")
    hold_p.add_argument("--work", type=Path, default=Path("out/eval/logs"), help="per-run service logs")
    hold_p.add_argument("--in-process", action="store_true",
                        help="the oracle mode in one process, faster than real time")  # fmt: skip
    hold_p.set_defaults(func=cmd_eval)
    faults_p = ev_sub.add_parser("faults", help="scripted fault experiments during a hold: one row per fault")
    faults_p.add_argument("--fault", action="append", metavar="NAME", help="repeatable; default: every fault")
    faults_p.add_argument("--mode", choices=("oracle", "vision"), default="oracle",
                          help="the simulator's stand-in pose (default, less CPU) or the real vision")  # fmt: skip
    faults_p.add_argument("--seed", type=int, default=0, help="simulator and fault seed")
    faults_p.add_argument("--scene", default="college-room")
    faults_p.add_argument("--json", type=Path, default=Path("out/eval/faults.json"))
    faults_p.add_argument("--work", type=Path, default=Path("out/eval/faults"), help="per-fault logs")
    faults_p.set_defaults(func=cmd_eval_faults)
    soak_p = ev_sub.add_parser("soak", help="one long hold: memory growth, restarts, map size, error per window")
    soak_p.add_argument("--minutes", type=float, default=30.0, help="[min] of holding (default 30; 2 for a check)")
    soak_p.add_argument("--mode", choices=("vision", "oracle"), default="vision",
                        help="the real vision (default) or the simulator's stand-in pose")  # fmt: skip
    soak_p.add_argument("--scene", default="college-room")
    soak_p.add_argument("--seed", type=int, default=0, help="simulator seed")
    soak_p.add_argument("--push-every", type=float, default=0.0, metavar="MIN",
                        help="[min] push 20 cm sideways this often (default 0: no push, a pure hold)")  # fmt: skip
    soak_p.add_argument("--json", type=Path, default=Path("out/eval/soak.json"))
    soak_p.add_argument("--work", type=Path, default=Path("out/eval/soak"), help="run.log, truth.tum, cpu.json")
    soak_p.set_defaults(func=cmd_eval_soak)
    rc_p = ev_sub.add_parser("record-check", help="count every bus message beside a running recorder, then compare "
                             "with its MCAP file (per key, and control/command's sequence)")  # fmt: skip
    rc_p.add_argument("mcap", type=Path, metavar="FILE.mcap", help="the file the recorder is writing")
    rc_p.add_argument("--duration", type=float, help="[s] stop counting after this long (default: the recorder's end)")
    _add_bus_args(rc_p)
    rc_p.set_defaults(func=cmd_eval_record_check)

    router = sub.add_parser("router", help="a Zenoh router (hub of the bus; every service connects to it)")
    router.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="endpoint(s) to listen on (default tcp/127.0.0.1:7447)"
    )
    router.add_argument("--secure", type=Path, metavar="DIR", help="TLS, mTLS, access control (`dronestab certs`)")
    router.set_defaults(func=cmd_router)

    certs = sub.add_parser("certs", help="make the CA and one key + certificate per identity for `--secure DIR`")
    certs.add_argument("dir", type=Path, metavar="DIR")
    certs.add_argument("--services", nargs="+", metavar="ROLE", help="service identities (default: every role)")
    certs.add_argument("--operators", type=int, default=1, help="operator identities: operator, operator-2, ...")
    certs.add_argument("--days", type=int, default=365, help="[days] validity of the certificates")
    certs.add_argument("--force", action="store_true", help="overwrite the certificates in a non-empty DIR")
    certs.set_defaults(func=cmd_certs)

    sch = sub.add_parser("schemas", help="message schemas")
    sch_sub = sch.add_subparsers(dest="schemas_command", metavar="SUBCOMMAND", required=True)
    exp = sch_sub.add_parser("export", help="write one JSON Schema per message type into DIR")
    exp.add_argument("dir", type=Path)
    exp.set_defaults(func=cmd_schemas_export)
    _add_bus_introspection(sub)

    bench = sub.add_parser("bench", help="benchmarks (print a table, write JSON)")
    bench.add_argument("what", choices=("link", "sim", "fusion", "vision", "flood"))
    bench.add_argument("--quick", action="store_true", help="fewer repetitions")
    bench.add_argument("--json", type=Path, help="where to write the JSON results")
    bench.add_argument("--frames", type=int, help="vision: length of the rendered sequence (default 360)")
    bench.add_argument("--peer", choices=("orbslam3",), help="vision: also run a peer SLAM on the same frames")
    bench.add_argument("--flight", type=float, default=0.0, metavar="M", help="vision: fly an M-metre loop, no hover")
    bench.add_argument("--hover", type=float, default=0.0, metavar="S",
                       help="vision: also a long synthetic hover, keyframe culling on and off")  # fmt: skip
    bench.add_argument("--rate", type=float, default=10_000.0, help="[msg/s] flood: the flood rate (default 10000)")
    bench.add_argument("--seconds", type=float, default=20.0, help="[s] flood: each phase (default 20)")
    bench.add_argument("--processes", type=int, default=1, help="flood: flooder processes sharing the rate")
    bench.set_defaults(func=cmd_bench)

    demo = sub.add_parser("demo", help="the main job: sim + link processes, scripted take-off, hover, landing")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    demo.add_argument("--duration", type=float, default=8.0, help="[s] onboard hover between take-off and landing")
    demo.add_argument("--scene", default="college-room", help="simulator scene (default college-room)")
    demo.add_argument("--fake-drone", action="store_true", help="the scripted fake drone instead of the simulator")
    demo.add_argument("--address", default="127.0.0.1", help="loopback address of the simulated drone")
    demo.add_argument("--seed", type=int, default=0, help="simulator seed")
    demo.add_argument("--push", type=float, default=0.0, metavar="DY", help="[m] push sideways during the hover")
    demo.set_defaults(func=cmd_demo)

    docs = sub.add_parser("docs", help="regenerate docs/architecture.svg and the tables of docs/services/*.md")
    docs.add_argument("--check", action="store_true", help="only check they are current (exit 1 if not)")
    docs.set_defaults(func=cmd_docs)

    view = sub.add_parser(
        "view", help="the rerun viewer bridge: log the bus (video, map, poses, series) to rerun",
        conflict_handler="resolve",
    )  # fmt: skip
    view.add_argument("--save", type=Path, metavar="FILE.rrd", help="write the recording to this file")
    view.add_argument("--serve", action="store_true", help="serve gRPC on 127.0.0.1 for `rerun --connect`")
    view.add_argument("--serve-port", type=int, default=9876, help="port for --serve (default 9876)")
    view.add_argument("--spawn", action="store_true", help="start a rerun viewer window (needs a display)")
    view.add_argument("--web", action="store_true", help="serve the rerun web viewer on 127.0.0.1 for a browser")
    view.add_argument("--web-port", type=int, default=9090, help="HTTP port for --web (default 9090)")
    view.add_argument(
        "--video",
        choices=("stream", "jpeg", "grey", "off"),
        default="stream",
        help="stream: the H.264 as is (default, cheapest); jpeg/grey: decoded images; off",
    )
    view.add_argument("--duration", type=float, help="[s] stop after this long")
    _add_bus_args(view)
    view.add_argument("--drone-id", action="append", metavar="ID", help="the drone to log (default ardrone); "
                      "repeat for several in one recording, each under /<ID>/")  # fmt: skip
    view.add_argument("--all", action="store_true", help="every drone whose link is on the bus, each under /<ID>/")
    view.set_defaults(func=cmd_view)
    rec = sub.add_parser("record", help="record the bus to an MCAP file; --info FILE: what a recording holds")
    rec.add_argument("file", type=Path, metavar="FILE.mcap")
    rec.add_argument(
        "--info", action="store_true", help="print channels, counts, duration, complete/truncated (no bus)"
    )
    rec.add_argument("--only", action="append", metavar="PATTERN", help="fnmatch on the topic, e.g. 'link/*'")
    rec.add_argument("--duration", type=float, help="[s] stop after this long (default: until SIGINT/SIGTERM)")
    rec.add_argument("--all-drones", action="store_true", help="record dronestab/** (overrides --drone-id)")
    _add_bus_args(rec)
    rec.set_defaults(func=cmd_record)

    rep = sub.add_parser(
        "replay", help="republish an MCAP recording with its original timing", conflict_handler="resolve"
    )
    rep.add_argument("file", type=Path, metavar="FILE.mcap")
    rep.add_argument("--speed", type=float, default=1.0, help="time scale, 2 = twice as fast (default 1)")
    rep.add_argument("--only", action="append", metavar="PATTERN", help="fnmatch on the topic, e.g. 'link/*'")
    rep.add_argument(
        "--wait-subscribers", type=float, default=2.0, help="[s] wait this long for a subscriber first (default 2)"
    )
    _add_bus_args(rep)
    rep.add_argument("--drone-id", help="republish under this drone id (default: the recorded keys)")
    rep.set_defaults(func=cmd_replay)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2) if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s", stream=sys.stderr)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, RuntimeError) as exc:  # config and bus errors: a clear message, no traceback
        if args.verbose:
            raise
        print(f"dronestab {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
