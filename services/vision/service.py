"""`dronestab vision`: the tracker process on the bus, and the mapper process it starts (`dronestab vision mapper`).

Two processes because GTSAM holds the GIL for a whole solve (DESIGN.md): the tracker must never wait for the mapper.

Tracker process (`VisionService`, liveliness `alive/vision`):
- Zenoh callback threads only enqueue: `link/video` access units go to the decoder thread's FIFO (every unit is
  decoded — a P frame needs its predecessors — but only the newest decoded picture is kept for the tracker, so a
  slow frame makes the tracker skip frames, never fall behind); `link/navdata`, `fusion/state` are latest-value;
  `vision/map` snapshots are queued for the worker.
- the decoder thread starts with the link's current GOP (the `link/gop` query, services/link/gop.py): the units
  since the last IDR, decoded before the live ones (those the GOP held are skipped), so a service started mid-GOP
  has its first picture at once instead of waiting up to a GOP (1 s) for the next IDR.
- the worker (`vision-tracker`) owns `TrackerCore`: applies map snapshots, tracks the newest frame, publishes
  `vision/pose` for every frame it tracks and `vision/keyframe` candidates, and every
  `TrackerConfig.stats_period_s` the per-point found/attempted counts since the last report (`vision/stats`,
  lossless: the mapper adds them up and culls the points the tracker keeps failing to find).
- `ops/keyframe` (the paper's initialisation steps, or a keyframe on request) runs under the core's lock; the
  second initialisation step's reply waits (bounded) for the mapper's answer.
- it starts the mapper as a child process and restarts it if it dies (with a checkpoint the new mapper resumes the
  map, else it starts an empty one and the tracker tracks on its mirror until the next initialisation).
- with `resume_file` (checkpoint.py) a restarted tracker starts from its predecessor's map checkpoint: the mirror,
  the keyframe images and the reset counter, so it tracks from its first frame (no new initialisation) and fusion
  keeps its map alignment; the mapper it starts gets the same file. A clean stop removes the file.
- one log line once the first good pose is out: the start's timeline in seconds since the process started (a warm
  spare: since it was told to go) — bus session up, checkpoint loaded, GOP decoded, first picture, first non-lost
  pose, first good pose.

Mapper process (`MapperService`, liveliness `alive/mapper`): `vision/keyframe` candidates in arrival order into
`MapperCore`; `vision/stats` reports applied before each candidate (culled points go out as a "cull" snapshot); a
snapshot on `vision/map` after every change; global bundle adjustment when idle, aborted between iterations as soon
as a candidate waits. With `resume_file` it starts from the checkpoint's map and writes the checkpoint (its own
writer thread, at most every `CHECKPOINT_PERIOD_S` while the map changes, at once after an initialisation or a
reset). Whenever a tracker's liveliness token appears (a restarted tracker; the tracker that started it, at start)
it publishes a snapshot of its map at once, so that tracker's mirror is current without waiting for a change.
"""

from __future__ import annotations

import logging
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Final

import numpy as np
import numpy.ma  # (np.unique imports it lazily: ~65 ms of the first tracked frame after a restart)

from dronestab.runner import run_until_stopped
from schemas import topics
from schemas.base import now_ns
from schemas.fusion_state import FusionState
from schemas.keyframe import KeyframeCandidate
from schemas.map_update import MapUpdate
from schemas.navdata import Navdata
from schemas.ops import OpsReply, OpsRequest
from schemas.point_stats import PointStats
from schemas.video import VideoFrame
from schemas.vision_pose import VisionPose
from services.link.gop import LiveJoin, starts_gop
from services.vision import checkpoint
from services.vision.camera import FovCamera
from services.vision.config import TrackerConfig
from services.vision.core import TrackerCore
from services.vision.map import Camera
from services.vision.mapper_config import InitConfig, MapperConfig

log = logging.getLogger(__name__)

SERVICE_NAME: Final = "vision"
MAPPER_NAME: Final = "mapper"
STATUS_PERIOD_S: Final = 5.0  # [s] between status log lines
VIDEO_QUEUE_MAX: Final = 120  # access units waiting for the decoder (4 s at 30 Hz)
INIT_REPLY_TIMEOUT_S: Final = 20.0  # [s] longest wait for the mapper's initialisation answer
MAPPER_RESTART_S: Final = 0.5  # [s] delay before restarting a dead mapper (the supervisor's first backoff)
HISTORY_FIFO_LEN: Final = 2000  # [messages] navdata/fusion states between two tracker loops (200 Hz: ~10 s)
STATS_QUEUE_MAX: Final = 120  # vision/stats reports waiting for the mapper (2 min at 1 Hz, behind a long solve)
GOP_QUERY_TIMEOUT_S: Final = 1.0  # [s] longest wait for the link's answer to link/gop (no link: at once)


_go_monotonic: float | None = None  # [s] a warm spare's takeover (`vision --standby`): its timeline starts there


def took_over() -> None:
    """A warm spare was told to go: its start timeline counts from now, not from its (earlier) process start."""
    global _go_monotonic
    _go_monotonic = time.monotonic()


def process_age_s() -> float:
    """[s] since this process started (Linux /proc/self/stat; NaN where that is not readable), or since a warm
    spare's takeover (`took_over`)."""
    if _go_monotonic is not None:
        return time.monotonic() - _go_monotonic
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])  # field 22, starttime [clock ticks since boot]
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


class VisionService:
    """The tracker process. `mapper_argv`: the mapper's command line (None: do not start one, e.g. in tests that
    run it themselves)."""

    def __init__(
        self,
        bus: object,
        camera: Camera | None = None,
        mapper_argv: Sequence[str] | None = None,
        tracker_config: TrackerConfig | None = None,
        resume_file: Path | None = None,
    ):
        from dronestab.bus import Bus
        from services.link.video_decode import H264Decoder

        assert isinstance(bus, Bus)
        self.bus = bus
        age = process_age_s()
        # the start's timeline [s since the process started], logged with the first good pose
        self._timeline: dict[str, float] = {"bus": age - (now_ns() - bus.started_ns) * 1e-9}
        self._timeline_logged = False
        self._join = LiveJoin()
        self.core = TrackerCore(camera or FovCamera.ardrone2_front(), tracker_config)
        self._resume_file = resume_file  # read by the tracker thread as it starts, while the decoder joins the video
        self._resumed_at: float | None = None  # [s] monotonic: a checkpoint was loaded, no good pose yet
        self.lock = threading.Lock()
        self.init_answer = threading.Condition(self.lock)
        self.stopped = threading.Event()
        self._stop = threading.Event()
        self._decoder = H264Decoder("gray", drop_corrupt=True)  # a damaged picture would track to a wrong pose
        self._units: queue.Queue[VideoFrame] = queue.Queue(VIDEO_QUEUE_MAX)
        self._maps: queue.Queue[MapUpdate] = queue.Queue(100)
        self._newest: tuple[np.ndarray, int, int] | None = None
        self._newest_cv = threading.Condition()
        self.dropped_units = 0
        self.skipped_frames = 0
        self.published = 0
        self._pose_pub = bus.publisher(topics.VISION_POSE, VisionPose)
        self._kf_pub = bus.publisher(topics.VISION_KEYFRAME, KeyframeCandidate, lossless=True)
        self._stats_pub = bus.publisher(topics.VISION_STATS, PointStats, lossless=True)
        # Every navdata and fusion state goes to the core (its init keyframes look up the attitude and the filter at
        # the image's exposure in their histories); drained each tracker loop.
        self._nav = bus.subscribe_fifo(topics.LINK_NAVDATA, Navdata, maxlen=HISTORY_FIFO_LEN)
        self._fusion = bus.subscribe_fifo(topics.FUSION_STATE, FusionState, maxlen=HISTORY_FIFO_LEN)
        bus.subscribe(topics.LINK_VIDEO, VideoFrame, self._on_unit)
        bus.subscribe(topics.VISION_MAP, MapUpdate, self._on_map)
        bus.serve_ops("keyframe", self._ops_keyframe)
        self._mapper_argv = list(mapper_argv) if mapper_argv else None
        self._mapper: subprocess.Popen[bytes] | None = None
        self._mapper_restart_at: float | None = None  # [s] monotonic: when a dead mapper is started again
        self._threads = [
            threading.Thread(target=self._decode_loop, name="vision-decoder", daemon=True),
            threading.Thread(target=self._track_loop, name="vision-tracker", daemon=True),
        ]

    def _resume(self, path: Path, identity: checkpoint.Identity) -> None:
        def make(kid: int, image: np.ndarray, T: np.ndarray, frame_number: int, t_ns: int) -> object:
            return self.core.tracker.make_keyframe(kid, image, T, t_sample_ns=t_ns, frame_number=frame_number)

        ckpt = checkpoint.read_checkpoint(path, identity, make)  # type: ignore[arg-type]
        if ckpt is None:
            return
        self.core.resume(ckpt.map, now_ns())
        self._resumed_at = time.monotonic() if self.core.state == "tracking" else None
        log.info("resumed map %s from %s (%.1f s old): reset counter %d, version %d, %d keyframes, %d points",
                 ckpt.map_uuid or "(none)", path, ckpt.age_s, ckpt.map.reset_counter, ckpt.map.version,
                 len(self.core.map.keyframes), len(self.core.map.points))  # fmt: skip

    # --- callbacks (never block) ----------------------------------------------------------------------------------
    def _on_unit(self, unit: VideoFrame) -> None:
        if unit.camera != "front":
            return
        try:
            self._units.put_nowait(unit)
        except queue.Full:
            self.dropped_units += 1

    def _on_map(self, update: MapUpdate) -> None:
        try:
            self._maps.put_nowait(update)
        except queue.Full:
            log.warning("map update queue full: dropping a snapshot")

    # --- threads --------------------------------------------------------------------------------------------------
    def start(self) -> None:
        for t in self._threads:
            t.start()
        self._start_mapper()

    def stop(self) -> None:
        self._stop.set()
        with self._newest_cv:
            self._newest_cv.notify_all()
        for t in self._threads:
            t.join(timeout=3.0)
        if self._mapper is not None and self._mapper.poll() is None:
            self._mapper.terminate()
            try:
                self._mapper.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self._mapper.kill()
                self._mapper.wait()
        if self._resume_file is not None and not self.stopped.is_set():
            checkpoint.remove(self._resume_file)  # a clean stop (the mapper gone first): nothing to resume
            # (a tracker that died keeps it: its restarted successor resumes the map)

    def _start_mapper(self) -> None:
        if self._mapper_argv is None:
            return
        self._mapper = subprocess.Popen(self._mapper_argv)
        log.info("mapper started, pid %d", self._mapper.pid)

    def _check_mapper(self) -> None:
        """Called every tracker loop (a waitpid, microseconds): a dead mapper is restarted MAPPER_RESTART_S after
        its death was seen, without pausing the tracking (it used to be checked with the 5 s status line and
        restarted after a 1 s sleep in this loop: the mapper came back 4.4 s after a SIGKILL and no pose was
        published for that second)."""
        if self._mapper is None or self._mapper.poll() is None:
            return
        now = time.monotonic()
        if self._mapper_restart_at is None:
            how = "it resumes the map's checkpoint" if self._resume_file is not None else "the map starts over"
            log.error("mapper exited with %s: restarting it (%s)", self._mapper.returncode, how)
            self._mapper_restart_at = now + MAPPER_RESTART_S
        elif now >= self._mapper_restart_at:
            self._mapper_restart_at = None
            self._start_mapper()

    def _mark(self, event: str) -> None:
        self._timeline.setdefault(event, process_age_s())

    def _join_stream(self) -> None:
        """Before the live units: the link's current GOP (`link/gop`), every unit decoded, the newest picture kept
        for the tracker; the live units it already held are skipped (`LiveJoin`). Nothing to join (no link, no
        IDR yet, an overflowed GOP, a non-front camera): the live stream's next IDR starts the decoder, as before."""
        t0 = time.monotonic()
        try:
            units = self.bus.query(topics.LINK_GOP, VideoFrame, GOP_QUERY_TIMEOUT_S)
        except Exception as exc:  # the bus going away as the service starts: the live stream's IDR, as before
            log.warning("asking the link for its GOP failed (%s): waiting for the next IDR", exc)
            return
        query_s = time.monotonic() - t0
        units.sort(key=lambda u: u.frame_number)  # stream order (a no-op unless replies came out of order)
        if not units or units[0].camera != "front" or not starts_gop(units[0]):
            log.info("no GOP to join from the link (%d units in %.3f s): waiting for the next IDR", len(units), query_s)
            return
        self._join.given(units)
        frames = 0
        for unit in units:
            decoded = self._decoder.decode(unit.data, unit.frame_type)
            frames += len(decoded)
            if decoded and unit is units[-1]:
                self._offer(decoded[-1].image, unit)
        self._mark("gop")
        log.info("joined the video mid-GOP: %d units (frames %d-%d) asked in %.3f s, %d decoded in %.3f s",
                 len(units), units[0].frame_number, units[-1].frame_number, query_s, frames,
                 time.monotonic() - t0 - query_s)  # fmt: skip

    def _offer(self, image: np.ndarray, unit: VideoFrame) -> None:
        """The newest decoded picture for the tracker (replacing one it has not taken: a skipped frame)."""
        self._mark("frame")
        with self._newest_cv:
            if self._newest is not None:
                self.skipped_frames += 1
            self._newest = (image, unit.t_sample_ns, unit.frame_number)
            self._newest_cv.notify()

    def _decode_loop(self) -> None:
        try:
            self._join_stream()
            while not self._stop.is_set():
                try:
                    unit = self._units.get(timeout=0.2)
                except queue.Empty:
                    continue
                if not self._join.keep(unit):
                    continue
                for frame in self._decoder.decode(unit.data, unit.frame_type):
                    self._offer(frame.image, unit)
        except Exception:
            log.exception("vision decoder died")
            self.stopped.set()

    def _track_loop(self) -> None:
        next_status = time.monotonic() + STATUS_PERIOD_S
        next_stats = time.monotonic() + self.core.tracker.config.stats_period_s
        try:
            if self._resume_file is not None:  # before any snapshot of the new mapper is applied
                with self.lock:
                    self._resume(self._resume_file, checkpoint.Identity.of(self.bus.drone_id, self.core.camera))
                self._mark("checkpoint")
            while not self._stop.is_set():
                if time.monotonic() >= next_stats:
                    next_stats = time.monotonic() + self.core.tracker.config.stats_period_s
                    with self.lock:
                        report = self.core.point_stats(now_ns())
                    if report is not None:
                        self._stats_pub.put(report)
                with self._newest_cv:
                    if self._newest is None:
                        self._newest_cv.wait(timeout=0.2)
                    item, self._newest = self._newest, None
                with self.lock:
                    self._apply_maps()
                    while (nav := self._nav.get()) is not None:
                        self.core.on_navdata(nav)
                    while (st := self._fusion.get()) is not None:
                        self.core.on_fusion(st)
                    if item is not None:
                        image, t_ns, number = item
                        pose, candidate = self.core.on_frame(image, t_ns, number)
                        self._pose_pub.put(pose)
                        if pose.quality != "lost":
                            self._mark("tracked")
                        if pose.quality == "good":
                            self._mark("good_pose")
                            self._log_timeline()
                        if self._resumed_at is not None and pose.quality == "good":
                            log.info("tracking the resumed map: first good pose %.2f s after loading it",
                                     time.monotonic() - self._resumed_at)  # fmt: skip
                            self._resumed_at = None
                        self.published += 1
                        if candidate is not None:
                            self._kf_pub.put(candidate)
                self._check_mapper()
                if time.monotonic() >= next_status:
                    next_status = time.monotonic() + STATUS_PERIOD_S
                    s = self.core.stats
                    log.info(
                        "vision: %s, frames %d tracked %d lost %d frozen %d (%d freezes) reloc %d, map %d points %d "
                        "keyframes, candidates %d, skipped %d, stage ms %s",
                        self.core.state, s.frames, s.tracked, s.lost, s.frozen, s.freezes, s.relocalised,
                        len(self.core.map.points),
                        len(self.core.map.keyframes), s.candidates, self.skipped_frames,
                        {k: round(v, 2) for k, v in self.core.median_stage_ms().items()},
                    )  # fmt: skip
        except Exception:
            log.exception("vision tracker died")
            self.stopped.set()

    def _log_timeline(self) -> None:
        if self._timeline_logged:
            return
        self._timeline_logged = True
        names = ("bus", "checkpoint", "gop", "frame", "tracked", "good_pose")
        log.info("start timeline [s since the process started]: %s",
                 ", ".join(f"{n} {self._timeline[n]:.3f}" for n in names if n in self._timeline))  # fmt: skip

    def _apply_maps(self) -> None:
        """Under the lock: apply every queued snapshot; wake an ops/keyframe reply waiting for the init answer."""
        changed = False
        while True:
            try:
                update = self._maps.get_nowait()
            except queue.Empty:
                break
            self.core.on_map(update)
            changed = changed or update.event in ("init", "init_failed")
        if changed:
            self.init_answer.notify_all()

    # --- ops ------------------------------------------------------------------------------------------------------
    def _ops_keyframe(self, req: OpsRequest) -> OpsReply:
        t0 = time.monotonic()
        with self.lock:
            out = self.core.request_keyframe(restart=req.restart)
            if out.candidate is not None:
                self._kf_pub.put(out.candidate)
            if not out.wait_for_init or not out.ok:
                return OpsReply(verb="keyframe", ok=out.ok, message=out.message, elapsed_s=time.monotonic() - t0)
            deadline = t0 + min(req.timeout_s, INIT_REPLY_TIMEOUT_S)
            while self.core.state == "waiting_init" and time.monotonic() < deadline:
                self._apply_maps()
                self.init_answer.wait(timeout=0.1)
            result = self.core.init_result
        if result is None:
            waited = time.monotonic() - t0
            why = f"{out.message}; the mapper did not answer within {waited:.1f} s (is it running?)"
            return OpsReply(verb="keyframe", ok=False, message=why, elapsed_s=waited)
        return OpsReply(verb="keyframe", ok=result[0], message=result[1], elapsed_s=time.monotonic() - t0)


def run_vision(bus: object, duration_s: float | None = None, stop: threading.Event | None = None,
               mapper_argv: Sequence[str] | None = None, camera: object | None = None,
               tracker_config: TrackerConfig | None = None, resume_file: Path | None = None) -> int:  # fmt: skip
    """Run the tracker (and its mapper child) until stopped; 0 on a clean stop."""
    svc = VisionService(bus, camera=camera, mapper_argv=mapper_argv, tracker_config=tracker_config,  # type: ignore[arg-type]
                        resume_file=resume_file)  # fmt: skip
    return run_until_stopped(svc, duration_s, stop)


def mapper_argv_for(connect: Sequence[str], drone_id: str, resume_file: Path | None = None) -> list[str]:
    """The command line of `dronestab vision mapper` connected like this process (writing `resume_file`)."""
    argv = [sys.executable, "-m", "dronestab", "vision", "mapper", "--watch-parent", "--drone-id", drone_id]
    for ep in connect:
        argv += ["--connect", ep]
    if resume_file is not None:
        argv += ["--resume-file", str(resume_file)]
    return argv


class MapperService:
    """The mapper process: candidates in arrival order, a snapshot after every change, global BA when idle."""

    IDLE_AFTER_S: Final = 0.5  # [s] quiet time before a global bundle adjustment

    def __init__(
        self,
        bus: object,
        camera: Camera | None = None,
        watch_parent: bool = False,
        mapper_config: MapperConfig | None = None,
        init_config: InitConfig | None = None,
        resume_file: Path | None = None,
    ):
        from dronestab.bus import Bus
        from services.vision.init import build_keyframe
        from services.vision.mapper_core import MapperCore

        # Started by the tracker process: exit with it (a restarted tracker starts a mapper of its own).
        self._parent = os.getppid() if watch_parent else None
        assert isinstance(bus, Bus)
        self.bus = bus
        self.core = MapperCore(camera or FovCamera.ardrone2_front(), mapper_config, init_config)
        self.stopped = threading.Event()
        self._stop = threading.Event()
        self._q: queue.Queue[KeyframeCandidate] = queue.Queue(200)
        self._stats: queue.Queue[PointStats] = queue.Queue(STATS_QUEUE_MAX)
        self._pub = bus.publisher(topics.VISION_MAP, MapUpdate, lossless=True)
        bus.subscribe(topics.VISION_KEYFRAME, KeyframeCandidate, self._on_candidate)
        bus.subscribe(topics.VISION_STATS, PointStats, self._on_stats)
        self._thread = threading.Thread(target=self._run, name="vision-mapper", daemon=True)
        self.published = 0
        self.skipped_trails = 0
        self._idle_done_version = -1
        self._identity = checkpoint.Identity.of(bus.drone_id, self.core.camera)
        self._writer: checkpoint.CheckpointWriter | None = None
        self._checkpointed: tuple[int, int] | None = None  # (reset counter, version) of the last checkpoint
        self._next_checkpoint = 0.0  # [s] monotonic
        if resume_file is not None:
            cam = self.core.camera

            def make(kid: int, image: np.ndarray, T: np.ndarray, frame_number: int, t_ns: int) -> object:
                return build_keyframe(kid, image, T, cam, frame_number=frame_number, t_sample_ns=t_ns)

            ckpt = checkpoint.read_checkpoint(resume_file, self._identity, make)  # type: ignore[arg-type]
            if ckpt is not None:
                self.core.resume(ckpt)
                self._checkpointed = (ckpt.map.reset_counter, ckpt.map.version)
                log.info("resumed map %s from %s (%.1f s old): reset counter %d, version %d, %d keyframes, %d "
                         "points", ckpt.map_uuid or "(none)", resume_file, ckpt.age_s, ckpt.map.reset_counter,
                         ckpt.map.version, len(ckpt.map.keyframes), len(ckpt.map.points))  # fmt: skip
            self._writer = checkpoint.CheckpointWriter(resume_file)
        # A tracker's token appearing (the one that started this mapper, or a restarted one): send it the map.
        self._republish = threading.Event()
        self._tracker_watch = bus.session.liveliness().declare_subscriber(
            topics.alive_key(bus.drone_id, SERVICE_NAME), self._on_tracker_token, history=True
        )

    def _on_tracker_token(self, sample: object) -> None:  # a Zenoh callback thread: never blocks
        import zenoh

        if isinstance(sample, zenoh.Sample) and sample.kind == zenoh.SampleKind.PUT:
            self._republish.set()

    def _on_candidate(self, c: KeyframeCandidate) -> None:
        try:
            self._q.put_nowait(c)
        except queue.Full:
            log.error("mapper queue full: keyframe candidate %d dropped", c.keyframe_id)

    def _on_stats(self, s: PointStats) -> None:
        try:
            self._stats.put_nowait(s)
        except queue.Full:
            log.warning("mapper statistics queue full: a vision/stats report dropped")

    def _apply_stats(self) -> None:
        while True:
            try:
                s = self._stats.get_nowait()
            except queue.Empty:
                return
            self._publish(self.core.on_stats(s))

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)
        self._tracker_watch.undeclare()
        if self._writer is not None:
            if not self._thread.is_alive():  # the map is no longer changing under us
                self._checkpoint(force=True)
            self._writer.close()

    def _publish(self, up: MapUpdate | None) -> None:
        if up is not None:
            self._pub.put(up)
            self.published += 1

    def _checkpoint(self, force: bool = False) -> None:
        """On the mapper thread (it owns the map): hand a changed map to the checkpoint writer, at once after a
        reset or an initialisation (a new reset counter), else at most every CHECKPOINT_PERIOD_S."""
        if self._writer is None:
            return
        m = self.core.map
        key = (m.reset_counter, m.version)
        if key == self._checkpointed:
            return
        now = time.monotonic()
        new_map = self._checkpointed is None or key[0] != self._checkpointed[0]
        if not (force or new_map or now >= self._next_checkpoint):
            return
        self._writer.submit(checkpoint.snapshot_map(m, self._identity, self.core.map_uuid, now_ns()))
        self._checkpointed = key
        self._next_checkpoint = now + checkpoint.CHECKPOINT_PERIOD_S

    def _run(self) -> None:
        next_status = time.monotonic() + STATUS_PERIOD_S
        try:
            while not self._stop.is_set():
                if self._parent is not None and os.getppid() != self._parent:
                    log.warning("the tracker process that started this mapper is gone: stopping")
                    break
                if self._republish.is_set():
                    self._republish.clear()
                    self._publish(self.core.snapshot(now_ns(), "a tracker appeared"))
                self._apply_stats()
                self._checkpoint()
                try:
                    c = self._q.get(timeout=self.IDLE_AFTER_S)
                except queue.Empty:
                    if self.core.map.version != self._idle_done_version:
                        self._publish(self.core.idle(lambda: not self._q.empty() or self._stop.is_set()))
                        self._idle_done_version = self.core.map.version
                else:
                    if c.reason == "trail" and not self._q.empty():
                        # A newer candidate waits: a trail frame is only worth following while it is the newest
                        # (the trails then step over the skipped ones), so the mapper never falls behind the video
                        # and the second init keyframe is not queued behind a backlog of them.
                        self.skipped_trails += 1
                        continue
                    try:
                        self._publish(self.core.on_candidate(c))
                    except ValueError as e:
                        log.error("keyframe candidate %d rejected: %s", c.keyframe_id, e)
                if time.monotonic() >= next_status:
                    next_status = time.monotonic() + STATUS_PERIOD_S
                    s = self.core.stats
                    log.info("mapper: %d keyframes, %d points; candidates %d, inits %d (failed %d), last %.0f ms, "
                             "published %d; culled %d keyframes, %d points (%d stats reports)",
                             len(self.core.map.keyframes), len(self.core.map.points), s.candidates, s.inits,
                             s.init_failures, s.last_ms, self.published, s.keyframes_culled, s.points_culled,
                             s.stats_reports)  # fmt: skip
        except Exception:
            log.exception("mapper died")
        finally:
            self.stopped.set()


def run_mapper(
    bus: object,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    watch_parent: bool = False,
    camera: object | None = None,
    mapper_config: MapperConfig | None = None,
    init_config: InitConfig | None = None,
    resume_file: Path | None = None,
) -> int:
    """Run the mapper until stopped (or, with `watch_parent`, until the process that started it is gone)."""
    svc = MapperService(
        bus,
        camera=camera,  # type: ignore[arg-type]
        watch_parent=watch_parent,
        mapper_config=mapper_config,
        init_config=init_config,
        resume_file=resume_file,
    )
    rc = run_until_stopped(svc, duration_s, stop)
    return 0 if svc._parent is not None and os.getppid() != svc._parent else rc
