"""The rerun bridge (`dronestab view`): subscribes to every topic of one drone and logs it to a rerun recording.

Role and threads: Zenoh callbacks (on Zenoh's threads) only append the decoded message to an `Inbox` (a bounded
FIFO for state messages, a bounded FIFO of access units for video) and return; one logging thread, the caller of
`Bridge.run`, drains it and does all the rerun work, so a slow sink never blocks the bus. Topics nobody publishes
are simply absent from the recording.

Time: every message is logged on the `sample_time` timeline at its `t_sample_ns` (the predicted pose at its
`t_predicted_ns`), so a replay lines up sensors by when they measured; rerun adds `log_time` (when the bridge logged)
by itself. Entity paths are in `services/viewer/blueprint.py`.

Video (`--video`). Measured with the link against the fake drone (640x360 H.264 at 30 fps, ~3 kB per unit, navdata
15 Hz), as the whole `dronestab view` process's CPU over 20 s on this 2-core machine (shared with the link and the
fake drone's encoder); "+ state" adds sim/truth, fusion/state and control/command at 30 Hz each:
| mode | CPU, video + navdata | CPU, + state | recording |
|---|---|---|---|
| `stream` (default) | 4.5 % | 12.4 % | ~0.13 MB/s |
| `jpeg` | 11.3 % | 19.2 % | ~1.1 MB/s |
| `grey` | 8.8 % | 17.5 % | ~1.2 MB/s |
| `off` | 2.2 % | | |
- `stream`: the drone's own Annex-B access units as `rr.VideoStream` (H.264) from the first IDR on; no decoding
  here (the viewer decodes: FFmpeg in the native viewer, WebCodecs in the web one).
- `jpeg`: every unit decoded with the shared `H264Decoder` (P frames need their references); the newest picture of
  each batch logged as a grey JPEG `rr.Image` (for a viewer without an H.264 decoder).
- `grey`: the same, uncompressed grey `rr.Image` (the .rrd compresses it).
In isolation (no bus): the VideoStream sample costs ~0.13 ms per frame, decoding ~0.65 ms, JPEG ~1.5 ms more; a
scalar row ~40 us, a Transform3D ~120 us, an ellipsoid ~230 us, hence the per-entity rate gates (`pose_rate_hz`,
`series_rate_hz`). `vision/keyframe` (full grey images for the mapper) is not logged: `vision/map` carries the
keyframe poses.
If the inbox overflows (the logger fell behind) the video resumes at the next IDR instead of showing a broken picture.

Sinks: `--save` an .rrd, `--serve` the in-process gRPC server on 127.0.0.1, `--spawn` a native viewer, `--web` the
gRPC server plus the rerun web viewer on 127.0.0.1 (`services/viewer/web.py`) for a browser.

Frames: world = map frame (z up, DESIGN.md); body x fwd, y left, z up; the camera frame of `T_map_cam` is taken as the
computer-vision one (x right, y down, z forward), which is rerun's Pinhole default.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from dronestab.bus import Bus
from schemas import topics
from schemas.base import Message, now_ns
from schemas.control_command import ControlCommand
from schemas.control_status import ControlStatus
from schemas.fusion_state import FusionState
from schemas.geometry import STATE_DIM
from schemas.link_status import LinkStatus
from schemas.map_update import MapUpdate
from schemas.navdata import Navdata
from schemas.sim_truth import SimTruth
from schemas.video import VideoFrame
from schemas.vision_pose import VisionPose
from services.link.pave import FrameType
from services.link.video_decode import NAL_IDR_SLICE, H264Decoder, iter_annexb_nal_types
from services.viewer import blueprint as bp
from services.viewer.web import DEFAULT_WEB_PORT, WebViewer, WebViewerError

log = logging.getLogger(__name__)

SERVICE_NAME: Final = "viewer"
APPLICATION_ID: Final = "dronestab"
LOOPBACK: Final = "127.0.0.1"  # --serve binds here only: the recording is not offered to the network
DEFAULT_SERVE_PORT: Final = 9876  # rerun's default: `rerun --connect` with no URL finds it

FRONT_CAMERA_WIDTH_PX: Final = 640
FRONT_CAMERA_HEIGHT_PX: Final = 360
FRONT_CAMERA_FOCAL_PX: Final = 560.0
"""[px] approximate focal length of the AR.Drone 2 front camera at 640x360 (~92 deg diagonal field of view); only
for drawing frusta. The vision service's calibrated camera model is the reference once it exists."""

BODY_AXIS_LENGTH_M: Final = 0.3  # [m] axes drawn at the fused / true body poses
PREDICTED_AXIS_LENGTH_M: Final = 0.15  # [m]
LEVEL_COLOURS = np.array([[230, 40, 40], [240, 220, 40], [40, 220, 40], [60, 120, 255]], np.uint8)
QUALITY_LEVEL: Final = {"good": 2.0, "poor": 1.0, "lost": 0.0}

VideoMode = Literal["stream", "jpeg", "grey", "off"]
VIDEO_MODES: Final[tuple[VideoMode, ...]] = ("stream", "jpeg", "grey", "off")


class ViewerError(RuntimeError):
    """The bridge cannot start as asked (no sink, no display for --spawn, no rerun executable)."""


@dataclass(frozen=True)
class ViewerConfig:
    """Tunables of the bridge, with units and ranges; validated on construction."""

    video: VideoMode = "stream"
    jpeg_quality: int = 75  # [1-100] for video="jpeg"
    inbox_messages: int = 20_000  # [messages] 100-1e6: state-message backlog before the oldest are dropped
    inbox_video_units: int = 90  # [access units] 10-1000: ~3 s of video backlog at 30 fps
    trajectory_max_points: int = 20_000  # [points] 100-1e6: oldest points dropped beyond this
    trajectory_min_step_m: float = 0.005  # [m] 0-1: a new trajectory point needs this much motion
    trajectory_rate_hz: float = 5.0  # [Hz] 0.1-100: how often the growing line strips are re-logged
    pose_rate_hz: float = 30.0  # [Hz] 1-1000: 3D poses (and the ellipsoid) per entity, in sample time
    series_rate_hz: float = 200.0  # [Hz] 1-10000: rows per time-series entity, in sample time
    error_window_ms: float = 100.0  # [ms] 1-2000: truth must lie this close around an estimate to compare
    ellipsoid_sigmas: float = 3.0  # [sigma] 0.1-10: half-axes of the covariance ellipsoid
    frustum_depth_m: float = 0.25  # [m] 0.01-10: depth of the keyframe frusta
    camera_focal_px: float = FRONT_CAMERA_FOCAL_PX  # [px] 10-10000: for frusta only
    poll_s: float = 0.05  # [s] 0.001-1: longest the logging thread sleeps before checking for stop

    def __post_init__(self) -> None:
        if self.video not in VIDEO_MODES:
            raise ViewerError(f"video must be one of {', '.join(VIDEO_MODES)}, got {self.video!r}")
        ranges: dict[str, tuple[float, float]] = {
            "jpeg_quality": (1, 100),
            "inbox_messages": (100, 1_000_000),
            "inbox_video_units": (10, 1000),
            "trajectory_max_points": (100, 1_000_000),
            "trajectory_min_step_m": (0.0, 1.0),
            "trajectory_rate_hz": (0.1, 100.0),
            "pose_rate_hz": (1.0, 1000.0),
            "series_rate_hz": (1.0, 10_000.0),
            "error_window_ms": (1.0, 2000.0),
            "ellipsoid_sigmas": (0.1, 10.0),
            "frustum_depth_m": (0.01, 10.0),
            "camera_focal_px": (10.0, 10_000.0),
            "poll_s": (0.001, 1.0),
        }
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ViewerError(f"{name} must lie in [{lo}, {hi}], got {value}")


# --- geometry (pure numpy; the project's conventions) -------------------------------------------------------------


def quat_xyzw_from_rpy(roll: float, pitch: float, yaw: float) -> npt.NDArray[np.float64]:
    """Body → world rotation R = Rz(yaw) Ry(pitch) Rx(roll) as a quaternion (x, y, z, w).

    With body x fwd, y left, z up these are right-handed rotations: roll > 0 right side down, pitch > 0 nose down,
    yaw > 0 counter-clockwise from above, the StateVector's signs.
    """
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ]
    )


def quat_xyzw_from_matrix(r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """A proper rotation matrix as a unit quaternion (x, y, z, w) (Shepperd's method)."""
    m = r
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    out = np.array(q, dtype=np.float64)
    return out / float(np.linalg.norm(out))


def matrices_from_quats_wxyz(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(K, 4) quaternions (w, x, y, z) → (K, 3, 3) rotation matrices (normalised first)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


def covariance_ellipsoid(
    cov3: npt.NDArray[np.float64], n_sigma: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Half-axes [m] and orientation (x, y, z, w) of the n-sigma ellipsoid of a 3x3 position covariance.

    The covariance is symmetrised and negative eigenvalues (numerical noise) clipped to 0.
    """
    sym = 0.5 * (cov3 + cov3.T)
    eigvals, eigvecs = np.linalg.eigh(sym)
    if np.linalg.det(eigvecs) < 0:
        eigvecs[:, 0] = -eigvecs[:, 0]
    half = n_sigma * np.sqrt(np.clip(eigvals, 0.0, None))
    return half, quat_xyzw_from_matrix(eigvecs)


def frustum_strips(
    poses: npt.NDArray[np.float64], width_px: float, height_px: float, focal_px: float, depth_m: float
) -> list[npt.NDArray[np.float64]]:
    """Line strips drawing the camera frusta of K poses T_map_cam (K, 7: x, y, z, qw, qx, qy, qz).

    Per camera three strips: the image rectangle at `depth_m` (closed, 5 points) and corner 0 - apex - corner 1,
    corner 2 - apex - corner 3, so every corner joins the apex. Camera frame x right, y down, z forward.
    """
    hw, hh = width_px / 2 / focal_px * depth_m, height_px / 2 / focal_px * depth_m
    corners_cam = np.array([[-hw, -hh, depth_m], [hw, -hh, depth_m], [hw, hh, depth_m], [-hw, hh, depth_m]])
    rot = matrices_from_quats_wxyz(poses[:, 3:7])
    apex = poses[:, 0:3]
    corners = np.einsum("kij,cj->kci", rot, corners_cam) + apex[:, None, :]  # (K, 4, 3) in the map frame
    strips: list[npt.NDArray[np.float64]] = []
    for k in range(len(poses)):
        c = corners[k]
        strips.append(np.vstack([c, c[:1]]))
        strips.append(np.vstack([c[0], apex[k], c[1]]))
        strips.append(np.vstack([c[2], apex[k], c[3]]))
    return strips


# --- small stateful helpers (owned by the logging thread) ---------------------------------------------------------


class Trajectory:
    """A growing polyline: a point is kept when it moved `min_step_m` from the last one, at most `max_points`
    (oldest dropped); `due(t)` says when the strip should be re-logged (at most `rate_hz`)."""

    def __init__(self, max_points: int, min_step_m: float, rate_hz: float) -> None:
        self._pts: collections.deque[tuple[float, float, float]] = collections.deque(maxlen=max_points)
        self._min_step2 = min_step_m * min_step_m
        self._period_ns = int(1e9 / rate_hz)
        self._last_emit_ns: int | None = None
        self._dirty = False
        self.t_last_ns = 0  # [ns] sample time of the newest point offered

    def add(self, t_ns: int, p: tuple[float, float, float]) -> None:
        self.t_last_ns = t_ns
        if self._pts:
            q = self._pts[-1]
            if (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2 < self._min_step2:
                return
        self._pts.append(p)
        self._dirty = True

    def due(self, wall_ns: int) -> bool:
        """True (and restarts the pacing) when there are new points and the last emission is old enough."""
        if not self._dirty or len(self._pts) < 2:
            return False
        if self._last_emit_ns is not None and 0 <= wall_ns - self._last_emit_ns < self._period_ns:
            return False
        self._last_emit_ns = wall_ns
        self._dirty = False
        return True

    def points(self) -> npt.NDArray[np.float64]:
        return np.array(self._pts, dtype=np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self._pts)


@dataclass(frozen=True)
class ErrorSample:
    """An estimate minus the truth interpolated at the estimate's time."""

    t_ns: int
    kind: str  # "filtered" or "predicted"
    error: npt.NDArray[np.float64]  # [m] world frame, estimate - truth


class ErrorTracker:
    """Compares estimates with the ground truth at the same sample time (linear interpolation of `sim/truth`).

    An estimate newer than the newest truth waits (bounded) until truth after it arrives; one that no truth sample
    brackets within `window_ns` on both sides is dropped. Truth older than the pending estimates is forgotten.
    """

    MAX_TRUTH: Final = 2000  # [samples] truth kept for interpolation
    MAX_PENDING: Final = 2000  # [estimates] waiting for a later truth

    def __init__(self, window_ns: int) -> None:
        self._window_ns = window_ns
        self._truth: collections.deque[tuple[int, npt.NDArray[np.float64]]] = collections.deque(maxlen=self.MAX_TRUTH)
        self._pending: collections.deque[tuple[int, str, npt.NDArray[np.float64]]] = collections.deque(
            maxlen=self.MAX_PENDING
        )

    def truth_at(self, t_ns: int) -> npt.NDArray[np.float64] | None:
        """Truth position at t_ns, interpolated between the samples around it (None if not bracketed)."""
        after: tuple[int, npt.NDArray[np.float64]] | None = None
        for sample in reversed(self._truth):  # estimates are recent: the scan is short
            if sample[0] == t_ns:
                return sample[1]
            if sample[0] < t_ns:
                if after is None or t_ns - sample[0] > self._window_ns or after[0] - t_ns > self._window_ns:
                    return None
                a = (t_ns - sample[0]) / (after[0] - sample[0])
                return (1 - a) * sample[1] + a * after[1]
            after = sample
        return None

    def add_truth(self, t_ns: int, p: npt.NDArray[np.float64]) -> list[ErrorSample]:
        if self._truth and t_ns <= self._truth[-1][0]:
            return []  # out of order or repeated: keep the buffer sorted
        self._truth.append((t_ns, p))
        return self._flush()

    def add_estimate(self, t_ns: int, kind: str, p: npt.NDArray[np.float64]) -> list[ErrorSample]:
        self._pending.append((t_ns, kind, p))
        return self._flush()

    def _flush(self) -> list[ErrorSample]:
        if not self._truth:
            return []
        newest = self._truth[-1][0]
        out: list[ErrorSample] = []
        keep: collections.deque[tuple[int, str, npt.NDArray[np.float64]]] = collections.deque(maxlen=self.MAX_PENDING)
        for t_ns, kind, p in self._pending:
            if t_ns > newest:
                if t_ns - newest <= 10 * self._window_ns:
                    keep.append((t_ns, kind, p))  # truth may still come
                continue
            truth = self.truth_at(t_ns)
            if truth is not None:
                out.append(ErrorSample(t_ns, kind, p - truth))
        self._pending = keep
        return out


class RateGate:
    """About `rate_hz` events per key at most, in *sample* time, so high-rate topics do not cost the logger more than
    the viewer can show. An event passes when it is at least JITTER_SLACK of a period after the last one that passed
    (a stream at exactly rate_hz with timing jitter is not halved); a jump back in time reopens the gate."""

    JITTER_SLACK: Final = 0.8

    def __init__(self, rate_hz: float) -> None:
        self._period_ns = int(self.JITTER_SLACK * 1e9 / rate_hz)
        self._last: dict[str, int] = {}

    def due(self, key: str, t_ns: int) -> bool:
        last = self._last.get(key)
        if last is not None and 0 <= t_ns - last < self._period_ns:
            return False
        self._last[key] = t_ns
        return True


# --- the inbox between Zenoh's threads and the logging thread -----------------------------------------------------


class Inbox:
    """What the Zenoh callbacks hand to the logging thread: never blocks the callback, counts what it drops."""

    def __init__(self, max_messages: int, max_video_units: int) -> None:
        self._cond = threading.Condition()
        self._msgs: collections.deque[tuple[str, Message]] = collections.deque()
        self._video: collections.deque[VideoFrame] = collections.deque()
        self._max_msgs = max_messages
        self._max_video = max_video_units
        self.dropped_messages = 0
        self.dropped_video = 0
        self._video_gap = False

    def put(self, topic: str, msg: Message) -> None:
        with self._cond:
            if len(self._msgs) >= self._max_msgs:
                self._msgs.popleft()
                self.dropped_messages += 1
            self._msgs.append((topic, msg))
            self._cond.notify()

    def put_video(self, frame: VideoFrame) -> None:
        with self._cond:
            if len(self._video) >= self._max_video:
                self._video.popleft()
                self.dropped_video += 1
                self._video_gap = True
            self._video.append(frame)
            self._cond.notify()

    def take(self, timeout_s: float) -> tuple[list[tuple[str, Message]], list[VideoFrame], bool]:
        """Everything queued (waiting up to timeout_s for something): (messages, video units, video had a gap)."""
        with self._cond:
            if not self._msgs and not self._video and timeout_s > 0:
                self._cond.wait(timeout_s)
            msgs, video, gap = list(self._msgs), list(self._video), self._video_gap
            self._msgs.clear()
            self._video.clear()
            self._video_gap = False
            return msgs, video, gap


# --- the bridge ---------------------------------------------------------------------------------------------------


@dataclass
class BridgeStats:
    """What the bridge did (for the summary line and tests)."""

    messages: collections.Counter[str] = field(default_factory=collections.Counter)
    video_units: int = 0
    video_logged: int = 0  # VideoStream samples or images logged
    video_skipped: int = 0  # units before the first IDR / after a gap
    handler_errors: int = 0
    unstamped: int = 0  # messages without t_sample_ns (logged at t_pub_ns or receipt time)
    cpu_s: float = 0.0  # process CPU while running (every thread: Zenoh, rerun, logging)
    wall_s: float = 0.0

    @property
    def cpu_share(self) -> float:
        """CPU time / wall time over the run: 1.0 = one core busy."""
        return self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0


class _CameraState:
    """Per-camera video state: stream sync, or the decoder and the newest decoded picture."""

    def __init__(self) -> None:
        self.synced = False
        self.decoder: H264Decoder | None = None
        self.static_logged = False


def _is_idr(frame: VideoFrame) -> bool:
    """Whether a decoder (ours or the viewer's) can start at this unit: PaVE IDR, or an IDR slice NAL when the
    PaVE type does not rule it out (the rule of `services.link.video_decode`)."""
    if frame.frame_type == FrameType.IDR:
        return True
    if frame.frame_type in (FrameType.P, FrameType.HEADERS):
        return False
    return NAL_IDR_SLICE in iter_annexb_nal_types(frame.data)


class Bridge:
    """Bus → rerun. `subscribe()` once, then `run()` (or `step()`) on the one logging thread."""

    def __init__(
        self, bus: Bus, rec: rr.RecordingStream, cfg: ViewerConfig | None = None, *, entity_root: str = ""
    ) -> None:
        self.bus = bus
        self.rec = rec
        self._root = f"{entity_root.strip('/')}/" if entity_root.strip("/") else ""  # "d2/": several drones, one rec
        self.cfg = cfg or ViewerConfig()
        self.inbox = Inbox(self.cfg.inbox_messages, self.cfg.inbox_video_units)
        self.stats = BridgeStats()
        traj = (self.cfg.trajectory_max_points, self.cfg.trajectory_min_step_m, self.cfg.trajectory_rate_hz)
        self._fusion_traj = Trajectory(*traj)
        self._truth_traj = Trajectory(*traj)
        self._errors = ErrorTracker(int(self.cfg.error_window_ms * 1e6))
        self._pose_gate = RateGate(self.cfg.pose_rate_hz)
        self._series_gate = RateGate(self.cfg.series_rate_hz)
        self._cameras: dict[str, _CameraState] = {}
        self._last_text: dict[str, str] = {}
        self._logged_errors: set[str] = set()
        self._handlers: dict[str, Callable[[Message], None]] = {
            topics.LINK_NAVDATA: self._on_navdata,  # type: ignore[dict-item]
            topics.LINK_STATUS: self._on_link_status,  # type: ignore[dict-item]
            topics.VISION_POSE: self._on_vision_pose,  # type: ignore[dict-item]
            topics.VISION_MAP: self._on_map,  # type: ignore[dict-item]
            topics.FUSION_STATE: self._on_fusion,  # type: ignore[dict-item]
            topics.CONTROL_COMMAND: self._on_command,  # type: ignore[dict-item]
            topics.CONTROL_STATUS: self._on_control_status,  # type: ignore[dict-item]
            topics.SIM_TRUTH: self._on_truth,  # type: ignore[dict-item]
        }

    # --- wiring -----------------------------------------------------------------------------------------------
    def subscribe(self) -> None:
        """Declare the subscribers (callbacks only enqueue) and log the static parts of the scene."""
        for topic in self._handlers:
            msg_type = topics.TOPICS[topic]
            self.bus.subscribe(topic, msg_type, self._enqueue(topic))
        if self.cfg.video != "off":
            self.bus.subscribe(topics.LINK_VIDEO, VideoFrame, self.inbox.put_video)
        self._log_static()

    def _enqueue(self, topic: str) -> Callable[[Message], None]:
        def deliver(msg: Message) -> None:  # on a Zenoh thread: append and return
            self.inbox.put(topic, msg)

        return deliver

    def _log_static(self) -> None:
        log = self._log
        log(bp.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log(bp.FUSION_BODY, rr.TransformAxes3D(BODY_AXIS_LENGTH_M), static=True)
        log(bp.TRUTH_BODY, rr.TransformAxes3D(BODY_AXIS_LENGTH_M), static=True)
        log(bp.FUSION_PREDICTED, rr.TransformAxes3D(PREDICTED_AXIS_LENGTH_M), static=True)
        log(
            bp.VISION_CAMERA,
            rr.Pinhole(
                focal_length=self.cfg.camera_focal_px,
                width=FRONT_CAMERA_WIDTH_PX,
                height=FRONT_CAMERA_HEIGHT_PX,
                image_plane_distance=self.cfg.frustum_depth_m,
            ),
            static=True,
        )
        series: dict[str, Sequence[str]] = {
            bp.ERROR_POSITION: ("x", "y", "z", "|e|"),
            bp.ERROR_PREDICTED: ("|e| predicted",),
            bp.FUSION_SIGMA: ("sigma x", "sigma y", "sigma z"),
            bp.FUSION_VELOCITY: ("vx", "vy", "vz"),
            bp.ALTITUDE_NAVDATA: ("navdata (ultrasound)",),
            bp.ALTITUDE_FUSION: ("fusion z",),
            bp.ALTITUDE_TRUTH: ("truth z",),
            bp.NAVDATA_BATTERY: ("battery",),
            bp.NAVDATA_ATTITUDE: ("roll", "pitch", "yaw"),
            bp.NAVDATA_VELOCITY: ("vx body", "vy body", "vz body"),
            bp.COMMAND_FRACTIONS: ("roll", "pitch", "yaw rate", "vz"),
            bp.COMMAND_HOVER: ("hover",),
            bp.CONTROL_ERROR: ("xy [m]", "z [m]", "yaw [rad]"),
            bp.LINK_RATES: ("navdata [Hz]", "video [fps]"),
            bp.VISION_INLIERS: ("inliers", "attempted"),
            bp.VISION_QUALITY: ("quality (2 good, 1 poor, 0 lost)",),
            bp.MAP_SIZE: ("points", "keyframes"),
        }
        for path, names in series.items():
            log(path, rr.SeriesLines(names=list(names)), static=True)

    # --- the logging loop ---------------------------------------------------------------------------------------
    def run(self, stop: threading.Event, duration_s: float | None = None) -> BridgeStats:
        """Log until `stop` is set or `duration_s` has passed; then drain what is queued. Returns the stats."""
        t_wall0, t_cpu0 = time.monotonic(), time.process_time()
        deadline = t_wall0 + duration_s if duration_s is not None else math.inf
        while not stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self.step(min(self.cfg.poll_s, left))
        self.step(0.0)
        self.stats.wall_s = time.monotonic() - t_wall0
        self.stats.cpu_s = time.process_time() - t_cpu0
        return self.stats

    def step(self, timeout_s: float) -> None:
        """Process everything queued (waiting up to timeout_s for the first message)."""
        msgs, video, gap = self.inbox.take(timeout_s)
        for topic, msg in msgs:
            self.stats.messages[topic] += 1
            self._guarded(topic, self._handlers[topic], msg)
        if video:
            self._guarded(topics.LINK_VIDEO, self._on_video_batch, video, gap)
        self._emit_trajectories()

    def _guarded(self, topic: str, fn: Callable[..., None], *args: object) -> None:
        try:
            fn(*args)
        except Exception as exc:  # one bad message must not stop the viewer
            self.stats.handler_errors += 1
            kind = f"{topic}:{type(exc).__name__}"
            if kind not in self._logged_errors:
                self._logged_errors.add(kind)
                log.warning("viewer: cannot log %s: %s (logged once per kind)", topic, exc, exc_info=True)

    def _at(self, msg: Message) -> int:
        """Put the sample-time cursor at the message's t_sample_ns; return it."""
        t_ns = msg.t_sample_ns
        if t_ns <= 0:
            self.stats.unstamped += 1
            t_ns = msg.t_pub_ns if msg.t_pub_ns > 0 else now_ns()
        self._set_time(t_ns)
        return t_ns

    def _log(self, path: str, *args: Any, **kwargs: Any) -> None:
        """rec.log under this bridge's entity root (`entity_root`, "" for a one-drone recording)."""
        self.rec.log(self._root + path, *args, **kwargs)

    def _set_time(self, t_ns: int) -> None:
        self.rec.set_time(bp.SAMPLE_TIMELINE, timestamp=np.datetime64(t_ns, "ns"))

    def _text(self, path: str, key: str, text: str, level: str = "INFO") -> None:
        """A text event, only when it changed since the last one under the same key."""
        if self._last_text.get(key) == text:
            return
        self._last_text[key] = text
        self._log(path, rr.TextLog(text, level=level))

    def _series(self, path: str, t_ns: int, values: float | Sequence[float] | npt.NDArray[np.float64]) -> None:
        """One row of a time series at the current time cursor, at most `series_rate_hz` per entity."""
        if self._series_gate.due(path, t_ns):
            self._log(path, rr.Scalars(values))

    def _transform(self, path: str, t_ns: int, translation: Sequence[float], quat_xyzw: Sequence[float]) -> bool:
        """A pose at the current time cursor, at most `pose_rate_hz` per entity; True if it was logged."""
        if not self._pose_gate.due(path, t_ns):
            return False
        self._log(path, rr.Transform3D(translation=translation, quaternion=rr.Quaternion(xyzw=quat_xyzw)))
        return True

    # --- handlers (logging thread) ------------------------------------------------------------------------------
    def _on_navdata(self, m: Navdata) -> None:
        t = self._at(m)
        self._series(bp.NAVDATA_BATTERY, t, m.battery_pct)
        self._series(bp.ALTITUDE_NAVDATA, t, m.altitude)
        self._series(bp.NAVDATA_ATTITUDE, t, [math.degrees(m.roll), math.degrees(m.pitch), math.degrees(m.yaw)])
        self._series(bp.NAVDATA_VELOCITY, t, [m.v_body.x, m.v_body.y, m.v_body.z])
        flags = " EMERGENCY" if m.emergency else ""
        flags += " LOW_BATTERY" if m.low_battery else ""
        self._text(bp.LOG_NAVDATA, "navdata", f"{m.ctrl_state_name or 'unknown'}{flags}", "WARN" if flags else "INFO")

    def _on_link_status(self, m: LinkStatus) -> None:
        t = self._at(m)
        self._series(bp.LINK_RATES, t, [m.navdata_rate_hz, m.video_fps])
        state = "connected" if m.connected else "disconnected"
        self._text(bp.LOG_LINK, "link", f"link {state} to {m.drone_address} ({m.navdata_mode} navdata)")
        if m.last_error:
            self._text(bp.LOG_LINK, "link_error", m.last_error, "WARN")

    def _on_vision_pose(self, m: VisionPose) -> None:
        t = self._at(m)
        p, q = m.T_map_cam.position, m.T_map_cam.orientation
        self._transform(bp.VISION_CAMERA, t, [p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
        self._series(bp.VISION_INLIERS, t, [float(m.inliers), float(m.attempted)])
        self._series(bp.VISION_QUALITY, t, QUALITY_LEVEL[m.quality])
        self._text(bp.LOG_VISION, "vision", f"tracking {m.quality}, scale {m.scale_status}, reset {m.reset_counter}")
        if m.tracked:
            tr = np.asarray(m.tracked, dtype=np.float64).reshape(-1, 4)
            self.log_tracked_features(t, "front", tr[:, :2], tr[:, 3] > 0.5, tr[:, 2].astype(np.int64))

    def log_tracked_features(
        self,
        t_ns: int,
        camera: str,
        uv_px: npt.NDArray[np.float64],
        ok: npt.NDArray[np.bool_] | None = None,
        level: npt.NDArray[np.int64] | None = None,
    ) -> None:
        """Draw tracked features (N, 2) [px] over a camera's video at t_ns: colour by pyramid level (PTAM's red,
        yellow, green, blue for levels 0-3), outliers (`ok` False) grey and small."""
        self._set_time(t_ns)
        n = len(uv_px)
        if level is not None:
            colors = LEVEL_COLOURS[np.clip(level, 0, len(LEVEL_COLOURS) - 1)]
        else:
            colors = np.tile(np.array([[40, 220, 40]], np.uint8), (n, 1))
        radii = np.full(n, 2.5)
        if ok is not None:
            colors = np.where(ok[:, None], colors, np.array([[150, 150, 150]], np.uint8)).astype(np.uint8)
            radii = np.where(ok, 2.5, 1.2)
        self._log(bp.features_entity(camera), rr.Points2D(uv_px, radii=radii, colors=colors))

    def _on_map(self, m: MapUpdate) -> None:
        t = self._at(m)
        pts = np.asarray(m.points, dtype=np.float64).reshape(-1, 3)
        self._log(bp.MAP_POINTS, rr.Points3D(pts, radii=0.01, colors=[200, 200, 200]))
        poses = np.asarray(m.keyframe_poses, dtype=np.float64).reshape(-1, 7)
        if len(poses):
            strips = frustum_strips(
                poses, FRONT_CAMERA_WIDTH_PX, FRONT_CAMERA_HEIGHT_PX, self.cfg.camera_focal_px, self.cfg.frustum_depth_m
            )
            self._log(bp.MAP_KEYFRAMES, rr.LineStrips3D(strips, radii=0.003, colors=[255, 170, 0]))
        else:
            self._log(bp.MAP_KEYFRAMES, rr.Clear(recursive=False))
        self._series(bp.MAP_SIZE, t, [float(len(pts)), float(len(poses))])
        self._text(bp.LOG_VISION, "map_reset", f"map reset counter {m.reset_counter}")

    def _on_fusion(self, m: FusionState) -> None:
        t = self._at(m)
        s = m.state
        pos = np.array([s.x, s.y, s.z])
        cov = np.asarray(m.covariance, dtype=np.float64).reshape(STATE_DIM, STATE_DIM)[:3, :3]
        if self._transform(bp.FUSION_BODY, t, pos.tolist(), quat_xyzw_from_rpy(s.roll, s.pitch, s.yaw).tolist()):
            half, quat = covariance_ellipsoid(cov, self.cfg.ellipsoid_sigmas)
            self._log(
                bp.FUSION_COVARIANCE,
                rr.Ellipsoids3D(centers=[pos], half_sizes=[half], quaternions=[quat], colors=[80, 160, 255, 90]),
            )
        self._series(bp.FUSION_SIGMA, t, np.sqrt(np.clip(np.diag(cov), 0.0, None)))
        self._series(bp.FUSION_VELOCITY, t, [s.vx, s.vy, s.vz])
        self._series(bp.ALTITUDE_FUSION, t, s.z)
        self._fusion_traj.add(t, (s.x, s.y, s.z))
        errors = self._errors.add_estimate(t, "filtered", pos)
        if m.t_predicted_ns > 0:  # logged at the time it predicts, to line up with the truth of that instant
            pr = m.predicted
            pred = np.array([pr.x, pr.y, pr.z])
            self._set_time(m.t_predicted_ns)
            rpy = quat_xyzw_from_rpy(pr.roll, pr.pitch, pr.yaw).tolist()
            self._transform(bp.FUSION_PREDICTED, m.t_predicted_ns, pred.tolist(), rpy)
            errors += self._errors.add_estimate(m.t_predicted_ns, "predicted", pred)
        self._log_errors(errors)

    def _on_truth(self, m: SimTruth) -> None:
        t = self._at(m)
        p, q = m.T_world_body.position, m.T_world_body.orientation
        self._transform(bp.TRUTH_BODY, t, [p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
        self._series(bp.ALTITUDE_TRUTH, t, p.z)
        self._truth_traj.add(t, (p.x, p.y, p.z))
        self._log_errors(self._errors.add_truth(t, np.array([p.x, p.y, p.z])))

    def _log_errors(self, samples: list[ErrorSample]) -> None:
        for e in samples:
            self._set_time(e.t_ns)
            norm = float(np.linalg.norm(e.error))
            if e.kind == "filtered":
                self._series(bp.ERROR_POSITION, e.t_ns, [*e.error.tolist(), norm])
            else:
                self._series(bp.ERROR_PREDICTED, e.t_ns, norm)

    def _on_command(self, m: ControlCommand) -> None:
        t = self._at(m)
        fractions = [0.0] * 4 if m.hover else [m.roll, m.pitch, m.yaw_rate, m.vz]
        self._series(bp.COMMAND_FRACTIONS, t, fractions)
        self._series(bp.COMMAND_HOVER, t, 1.0 if m.hover else 0.0)

    def _on_control_status(self, m: ControlStatus) -> None:
        t = self._at(m)
        self._series(bp.CONTROL_ERROR, t, [m.error_xy, m.error_z, m.error_yaw])
        reason = f" (hover: {m.hovering_reason})" if m.hovering_reason else ""
        self._text(bp.LOG_CONTROL, "control", f"mode {m.mode}{reason}")

    def _emit_trajectories(self) -> None:
        wall = now_ns()  # re-logging is paced on the wall clock; the strip is logged at its newest sample time
        for traj, path, color in (
            (self._fusion_traj, bp.FUSION_TRAJECTORY, [80, 160, 255]),
            (self._truth_traj, bp.TRUTH_TRAJECTORY, [40, 220, 40]),
        ):
            if traj.due(wall):
                self._set_time(traj.t_last_ns)
                self._log(path, rr.LineStrips3D([traj.points()], radii=0.004, colors=[color]))

    # --- video --------------------------------------------------------------------------------------------------
    def _on_video_batch(self, units: list[VideoFrame], gap: bool) -> None:
        self.stats.video_units += len(units)
        if gap:  # units were dropped before this batch: resume at the next IDR
            for cam in self._cameras.values():
                cam.synced = False
                cam.decoder = None
        newest: dict[str, tuple[int, npt.NDArray[np.uint8]]] = {}
        for u in units:
            cam = self._cameras.setdefault(u.camera, _CameraState())
            if self.cfg.video == "stream":
                self._log_stream_sample(cam, u)
                continue
            if cam.decoder is None:
                cam.decoder = H264Decoder("gray")
            frames = cam.decoder.decode(u.data, u.frame_type)
            if frames:
                newest[u.camera] = (u.t_sample_ns or u.t_pub_ns or now_ns(), frames[-1].image)
            else:
                self.stats.video_skipped += 1
        for camera, (t_ns, image) in newest.items():  # latest value: only the newest picture of the batch
            self._set_time(t_ns)
            img = rr.Image(image)
            entity = bp.camera_entity(camera)
            self._log(entity, img.compress(self.cfg.jpeg_quality) if self.cfg.video == "jpeg" else img)
            self.stats.video_logged += 1

    def _log_stream_sample(self, cam: _CameraState, u: VideoFrame) -> None:
        entity = bp.camera_entity(u.camera)
        idr = _is_idr(u)
        if not cam.synced:
            if not idr:
                self.stats.video_skipped += 1
                return
            cam.synced = True
        if not cam.static_logged:
            self._log(entity, rr.VideoStream(codec=rr.VideoCodec.H264), static=True)
            cam.static_logged = True
        self._at(u)
        self._log(entity, rr.VideoStream.from_fields(sample=u.data, is_keyframe=idr))
        self.stats.video_logged += 1


# --- sinks and the entry point ------------------------------------------------------------------------------------


def _display_available() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _rerun_executable() -> str | None:
    beside = Path(sys.executable).parent / "rerun"  # the venv's viewer, whatever PATH says
    return str(beside) if beside.is_file() else shutil.which("rerun")


@dataclass(frozen=True)
class Sinks:
    """Where the recording goes; at least one of save, serve, spawn, web (web implies the gRPC server of serve)."""

    save: Path | None = None
    serve: bool = False
    serve_port: int = DEFAULT_SERVE_PORT
    spawn: bool = False
    web: bool = False
    web_port: int = DEFAULT_WEB_PORT

    def __post_init__(self) -> None:
        if self.save is None and not self.serve and not self.spawn and not self.web:
            raise ViewerError("nothing to do: give --save FILE.rrd, --serve, --web and/or --spawn")
        if not 1 <= self.serve_port <= 65534:
            raise ViewerError(f"serve port must be in [1, 65534], got {self.serve_port}")
        if self.web:
            if not 1 <= self.web_port <= 65535 or self.web_port == self.serve_port:
                raise ViewerError(f"web port must be in [1, 65535] and differ from the serve port, got {self.web_port}")
            if _rerun_executable() is None:
                raise ViewerError("--web: no `rerun` executable beside this Python or on PATH (rerun-sdk)")
        if self.spawn:  # checked here, before the bus is opened (which waits for the router)
            if not _display_available():
                raise ViewerError(
                    "--spawn needs a display (DISPLAY / WAYLAND_DISPLAY unset); use --serve and run "
                    "`rerun --connect` where a display is, or --save FILE.rrd and open it later"
                )
            if _rerun_executable() is None:
                raise ViewerError("--spawn: no `rerun` executable beside this Python or on PATH (rerun-sdk)")

    @property
    def grpc_url(self) -> str:
        """The in-process gRPC server's URL (when serve or web)."""
        return f"rerun+http://{LOOPBACK}:{self.serve_port}/proxy"


def open_recording(
    drone_id: str, sinks: Sinks, blueprint: rrb.Blueprint | None = None
) -> tuple[rr.RecordingStream, list[str]]:
    """A recording stream with the requested sinks and the default blueprint (or `blueprint`); returns it and lines
    to show the operator (where to connect). `drone_id` names the recording (`d2+d3` for several)."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{drone_id}-{now_ns()}")
    out: list[rr.FileSink | rr.GrpcServerSink | rr.GrpcSink] = []
    lines: list[str] = []
    if sinks.save is not None:
        sinks.save.parent.mkdir(parents=True, exist_ok=True)
        out.append(rr.FileSink(str(sinks.save)))
        lines.append(f"recording to {sinks.save} (open with: rerun {sinks.save})")
    if sinks.serve or sinks.web:
        server = rr.GrpcServerSink(bind_ip=LOOPBACK, port=sinks.serve_port)
        out.append(server)
        lines.append(f"serving on {LOOPBACK} only: rerun --connect {server.uri}")
    if sinks.spawn:
        port = sinks.serve_port + 1 if sinks.serve or sinks.web else DEFAULT_SERVE_PORT
        rr.spawn(port=port, connect=False, executable_path=_rerun_executable(), hide_welcome_screen=True)
        out.append(rr.GrpcSink(f"rerun+http://{LOOPBACK}:{port}/proxy"))
        lines.append(f"spawned a viewer on port {port}")
    rec.set_sinks(*out, default_blueprint=blueprint or bp.default_blueprint())
    rec.send_recording_name(f"dronestab {drone_id}")
    return rec, lines


def run_viewer(
    bus: Bus,
    sinks: Sinks,
    cfg: ViewerConfig | None = None,
    *,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    say: Callable[[str], None] = print,
) -> int:
    """`dronestab view`: bridge one drone's bus to rerun until stopped or `duration_s`; print a summary."""
    rec, web = start_sinks(bus.drone_id, sinks, say)
    bridge = Bridge(bus, rec, cfg)
    bridge.subscribe()
    try:
        st = bridge.run(stop or threading.Event(), duration_s)
    finally:
        close_sinks(rec, web)
    say(f"viewer: {summary_line(bridge, st)}")
    return 0


def start_sinks(
    name: str, sinks: Sinks, say: Callable[[str], None], blueprint: rrb.Blueprint | None = None
) -> tuple[rr.RecordingStream, WebViewer | None]:
    """The recording with its sinks (and the web viewer with `--web`); says where to connect."""
    rec, lines = open_recording(name, sinks, blueprint)
    web: WebViewer | None = None
    if sinks.web:
        try:
            web = WebViewer.start(str(_rerun_executable()), sinks.grpc_url, sinks.web_port)
        except WebViewerError as exc:
            rec.disconnect()
            raise ViewerError(str(exc)) from exc
        lines.append(f"web viewer on {LOOPBACK} only: open {web.url}")
    for line in lines:
        say(f"viewer: {line}")
    return rec, web


def close_sinks(rec: rr.RecordingStream, web: WebViewer | None) -> None:
    rec.flush(timeout_sec=10.0)
    rec.disconnect()
    if web is not None:
        web.stop()


def summary_line(bridge: Bridge, st: BridgeStats) -> str:
    """What one bridge did, on one line (`CPU` is the whole process's)."""
    counts = ", ".join(f"{t} {n}" for t, n in sorted(st.messages.items())) or "none"
    return (
        f"{st.wall_s:.1f} s; messages: {counts}; video units {st.video_units} "
        f"(logged {st.video_logged}, skipped {st.video_skipped}); dropped {bridge.inbox.dropped_messages} messages, "
        f"{bridge.inbox.dropped_video} video units; handler errors {st.handler_errors}; "
        f"CPU {100 * st.cpu_share:.1f} % of one core"
    )
