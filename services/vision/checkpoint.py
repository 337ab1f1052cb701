"""The visual map's checkpoint: what a restarted vision process (tracker or mapper) resumes from (issue 7).

Role: the mapper process owns the map and writes the checkpoint (`dronestab vision --resume-file PATH`, handed to the
mapper it starts; `dronestab up` gives `RUN_DIR/vision-map.npz`); the tracker process and the mapper both read it
once at start. Without it a killed tracker's successor starts a new mapper with an empty map (its `--watch-parent`
mapper dies with it), vision stays lost until someone initialises again, and control hovers on the firmware and
drifts; a killed mapper's successor knew nothing of the map the tracker still tracks on.

What is in it (one `.npz`, written to `PATH.tmp` and renamed over `PATH`, so a reader never sees half of one):
- the run identity: the drone id, the camera (its model's repr: type and every parameter), the map's uuid (a new
  one per initialisation), the reset counter and version, the time it was written (bus clock, ns);
- every keyframe: id, `T_world_cam`, frame number and sample time, fixed (the gauge), its rotation prior, and its
  level-0 grey image as PNG bytes (the images never travel back on the bus: the tracker needs them for its mirror's
  patches, the mapper for re-finding and epipolar search; the pyramids and corners are rebuilt from them);
- every point: id, position, patch source (keyframe, level, level-0 pixel), normal, the tracker's found/attempted
  counts, and its observations (keyframe id, level-0 pixel);
- the map's next ids and `scale_metric`. An empty map (right after a reset) is checkpointed too: its reset counter
  lets a restarted mapper keep counting up, so fusion never mistakes a new map for the one it aligned.

The map keeps the same frame, points and reset counter across the restart, so fusion's map -> world alignment stays
valid and it re-acquires the poses like a lost track (no re-base). A file is refused, with a log line, when it is
unreadable or malformed (the service then starts with an empty map, it does not crash), written for another drone
or camera, or older than `RESUME_WITHIN_S` (its modification time: the writer touches it every `CHECKPOINT_PERIOD_S`
while its mapper runs, so a steady map's file stays fresh and a dead run's goes stale). A clean stop of the tracker
removes it (service.py): nothing for a next process to resume.

`CheckpointWriter` is the mapper's writer thread (PNG encoding once per keyframe, the file write), fed a
`MapSnapshot` taken on the mapper's thread (`snapshot_map`: small array copies, the images by reference — a
keyframe's image never changes), latest value only.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import cv2
import numpy as np
import numpy.typing as npt

from services.vision.map import Camera, Keyframe, Map, MapPoint

log = logging.getLogger(__name__)

FORMAT: Final = "dronestab-vision-map-1"
CHECKPOINT_PERIOD_S: Final = 1.0  # [s] a changed map is written at most this often; the file is touched this often
RESUME_WITHIN_S: Final = 30.0  # [s] a checkpoint older than this is a stale run's (the supervisor restarts in ~1.5 s)
PNG_LEVEL: Final = 1  # [0-9] PNG compression: fast (the file is written ~1 Hz, the images once each)
NS_PER_S: Final = 1_000_000_000

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]
KeyframeFactory = Callable[[int, Image, FloatArray, int, int], Keyframe]  # (id, image, T_world_cam, frame, t_ns)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (malformed, or another run's)."""


@dataclass(frozen=True)
class Identity:
    """Whose map: a checkpoint of another drone or camera is refused."""

    drone_id: str
    camera: str  # the camera model's repr (type and parameters)

    @classmethod
    def of(cls, drone_id: str, camera: Camera) -> Identity:
        return cls(drone_id, repr(camera))


@dataclass
class MapSnapshot:
    """A map taken on the mapper's thread for the writer: metadata, arrays, and the level-0 images by reference."""

    meta: dict[str, object]
    arrays: dict[str, np.ndarray]
    images: dict[int, Image]  # keyframe id -> level-0 grey image (never modified: not copied)


@dataclass
class Checkpoint:
    """A checkpoint read back: the map (keyframes built by the reader's factory), its uuid, age and metadata."""

    map: Map
    map_uuid: str
    age_s: float
    meta: dict[str, object] = field(default_factory=dict)


def snapshot_map(m: Map, identity: Identity, map_uuid: str, t_ns: int) -> MapSnapshot:
    """The map's checkpoint content (cheap: array copies; call it on the thread that owns the map)."""
    kf_ids = sorted(m.keyframes)
    kfs = [m.keyframes[k] for k in kf_ids]
    pts = [p for p in sorted(m.points.values(), key=lambda p: p.id) if not p.bad]
    rot = np.full((len(kfs), 3, 3), np.nan)
    rot_sigma = np.full(len(kfs), np.nan)
    for i, kf in enumerate(kfs):
        if kf.rotation_prior is not None:
            rot[i], rot_sigma[i] = kf.rotation_prior[0], kf.rotation_prior[1]
    obs_point: list[int] = []
    obs_kf: list[int] = []
    obs_uv: list[FloatArray] = []
    for i, p in enumerate(pts):
        for k, uv in sorted(p.observations.items()):
            obs_point.append(i)
            obs_kf.append(k)
            obs_uv.append(uv)
    arrays: dict[str, np.ndarray] = {
        "kf_ids": np.array(kf_ids, dtype=np.int64),
        "kf_T_world_cam": np.array([kf.T_world_cam for kf in kfs], dtype=np.float64).reshape(-1, 4, 4),
        "kf_frame_number": np.array([kf.frame_number for kf in kfs], dtype=np.int64),
        "kf_t_sample_ns": np.array([kf.t_sample_ns for kf in kfs], dtype=np.int64),
        "kf_fixed": np.array([kf.fixed for kf in kfs], dtype=bool),
        "kf_rotation_prior": rot,
        "kf_rotation_prior_sigma_rad": rot_sigma,
        "pt_ids": np.array([p.id for p in pts], dtype=np.int64),
        "pt_p_world": np.array([p.p_world for p in pts], dtype=np.float64).reshape(-1, 3),
        "pt_source_kf": np.array([p.source_kf for p in pts], dtype=np.int64),
        "pt_source_level": np.array([p.source_level for p in pts], dtype=np.int64),
        "pt_source_uv": np.array([p.source_uv for p in pts], dtype=np.float64).reshape(-1, 2),
        "pt_normal_world": np.array([p.normal_world for p in pts], dtype=np.float64).reshape(-1, 3),
        "pt_n_found": np.array([p.n_found for p in pts], dtype=np.int64),
        "pt_n_attempted": np.array([p.n_attempted for p in pts], dtype=np.int64),
        "obs_point": np.array(obs_point, dtype=np.int64),
        "obs_kf": np.array(obs_kf, dtype=np.int64),
        "obs_uv": np.array(obs_uv, dtype=np.float64).reshape(-1, 2),
    }
    meta: dict[str, object] = {
        "format": FORMAT,
        "drone_id": identity.drone_id,
        "camera": identity.camera,
        "map_uuid": map_uuid,
        "t_ns": int(t_ns),
        "reset_counter": int(m.reset_counter),
        "version": int(m.version),
        "scale_metric": bool(m.scale_metric),
        "next_kf": int(m._next_kf),
        "next_point": int(m._next_point),
    }
    return MapSnapshot(meta, arrays, {kf.id: kf.pyramid[0] for kf in kfs})


def encode_image(image: Image) -> bytes:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL])
    if not ok:
        raise CheckpointError(f"cannot PNG-encode a {image.shape} image")
    return bytes(buf.tobytes())


def write_snapshot(path: Path, snap: MapSnapshot, png_cache: dict[int, bytes] | None = None) -> None:
    """Write the snapshot to `path` atomically (through `path.tmp` and a rename). `png_cache` (keyframe id -> PNG
    bytes) saves re-encoding the images of keyframes already written; it is pruned to the snapshot's keyframes."""
    cache = png_cache if png_cache is not None else {}
    ids = [int(k) for k in snap.arrays["kf_ids"]]
    for k in [k for k in cache if k not in snap.images]:
        del cache[k]
    for k in ids:
        if k not in cache:
            cache[k] = encode_image(snap.images[k])
    pngs = [cache[k] for k in ids]
    arrays = dict(snap.arrays)
    arrays["kf_png"] = np.frombuffer(b"".join(pngs), dtype=np.uint8)
    arrays["kf_png_len"] = np.array([len(b) for b in pngs], dtype=np.int64)
    arrays["meta"] = np.frombuffer(json.dumps(snap.meta).encode(), dtype=np.uint8)
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tmp.open("wb") as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]
    os.replace(tmp, path)


def read_checkpoint(
    path: Path,
    identity: Identity,
    make_keyframe: KeyframeFactory,
    *,
    now_ns: int | None = None,
    max_age_s: float = RESUME_WITHIN_S,
) -> Checkpoint | None:
    """The checkpoint at `path` as a map, or None: none there, or refused (logged with the reason: unreadable,
    another drone's or camera's, older than `max_age_s`). `make_keyframe(id, image, T_world_cam, frame_number,
    t_sample_ns)` builds each keyframe (pyramid, corners) as the reader's process builds its own."""
    try:
        mtime_ns = path.stat().st_mtime_ns
    except FileNotFoundError:
        return None
    except OSError as exc:
        log.warning("ignoring the vision map checkpoint %s: %s; starting with an empty map", path, exc)
        return None
    now = time.time_ns() if now_ns is None else now_ns
    age_s = (now - mtime_ns) / NS_PER_S
    try:
        if age_s > max_age_s:
            raise CheckpointError(f"it is {age_s:.0f} s old (more than {max_age_s:.0f} s: a stale run's)")
        ckpt = _load(path, identity, make_keyframe)
    except Exception as exc:  # a damaged file fails in zipfile, numpy, json or cv2 in many ways: never crash on it
        log.warning("ignoring the vision map checkpoint %s: %s; starting with an empty map", path, exc)
        return None
    ckpt.age_s = age_s
    return ckpt


def _load(path: Path, identity: Identity, make_keyframe: KeyframeFactory) -> Checkpoint:
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    meta = json.loads(bytes(a["meta"]).decode())
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"not a {FORMAT} file")
    if meta["drone_id"] != identity.drone_id:
        raise CheckpointError(f"it is drone {meta['drone_id']!r}'s map, this is drone {identity.drone_id!r}")
    if meta["camera"] != identity.camera:
        raise CheckpointError(f"it was made with another camera ({meta['camera']}, this is {identity.camera})")
    kf_ids = a["kf_ids"].astype(np.int64)
    n_kf = len(kf_ids)
    lens = a["kf_png_len"].astype(np.int64)
    poses = a["kf_T_world_cam"].reshape(n_kf, 4, 4)
    if len(lens) != n_kf or int(lens.sum()) != len(a["kf_png"]) or not np.all(np.isfinite(poses)):
        raise CheckpointError("its keyframe arrays do not match")
    m = Map(reset_counter=int(meta["reset_counter"]), scale_metric=bool(meta["scale_metric"]))
    ends = np.cumsum(lens)
    png: Image = np.asarray(a["kf_png"], dtype=np.uint8)
    for i, kid in enumerate(kf_ids.tolist()):
        decoded = cv2.imdecode(png[ends[i] - lens[i] : ends[i]], cv2.IMREAD_GRAYSCALE)
        if decoded is None:
            raise CheckpointError(f"keyframe {kid}'s image does not decode")
        image: Image = np.asarray(decoded, dtype=np.uint8)
        kf = make_keyframe(kid, image, poses[i].copy(), int(a["kf_frame_number"][i]), int(a["kf_t_sample_ns"][i]))
        if kf.pyramid[0].shape != (kf.camera.height, kf.camera.width):
            raise CheckpointError(f"keyframe {kid}'s image is {image.shape[1]}x{image.shape[0]}, not the camera's")
        kf.fixed = bool(a["kf_fixed"][i])
        sigma = float(a["kf_rotation_prior_sigma_rad"][i])
        if np.isfinite(sigma):
            kf.rotation_prior = (a["kf_rotation_prior"][i].astype(np.float64).copy(), sigma)
        m.keyframes[kid] = kf
    ids = a["pt_ids"].astype(np.int64)
    n = len(ids)
    xyz, uv, nrm = a["pt_p_world"].reshape(n, 3), a["pt_source_uv"].reshape(n, 2), a["pt_normal_world"].reshape(n, 3)
    src, lvl = a["pt_source_kf"].reshape(n), a["pt_source_level"].reshape(n)
    found, attempted = a["pt_n_found"].reshape(n), a["pt_n_attempted"].reshape(n)
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(uv)) and np.all(np.isfinite(nrm))):
        raise CheckpointError("its points are not finite")
    points: list[MapPoint] = []
    for i, pid in enumerate(ids.tolist()):
        if int(src[i]) not in m.keyframes:
            raise CheckpointError(f"point {pid}'s source keyframe {int(src[i])} is not in it")
        mp = MapPoint(pid, xyz[i].astype(np.float64).copy(), int(src[i]), int(lvl[i]),
                      uv[i].astype(np.float64).copy(), nrm[i].astype(np.float64).copy())  # fmt: skip
        mp.n_found, mp.n_attempted = int(found[i]), int(attempted[i])
        points.append(mp)
        m.points[pid] = mp
    obs_uv = a["obs_uv"].reshape(-1, 2)
    for j, (pi, k) in enumerate(zip(a["obs_point"].tolist(), a["obs_kf"].tolist(), strict=True)):
        points[pi].observations[int(k)] = obs_uv[j].astype(np.float64).copy()
    m.version = int(meta["version"])
    m._next_kf = max([int(meta["next_kf"]), *[k + 1 for k in m.keyframes]])
    m._next_point = max([int(meta["next_point"]), *[p + 1 for p in m.points]])
    return Checkpoint(m, str(meta["map_uuid"]), 0.0, meta)


def touch(path: Path) -> None:
    """Mark the checkpoint fresh (its map has not changed, its writer still runs)."""
    with contextlib.suppress(FileNotFoundError):
        os.utime(path)


def remove(path: Path) -> None:
    path.unlink(missing_ok=True)
    path.with_name(path.name + ".tmp").unlink(missing_ok=True)


class CheckpointWriter:
    """The mapper's writer thread: `submit` a snapshot (the newest wins), written at most every `period_s`; the file
    is touched every `period_s` meanwhile. `close()` writes a pending snapshot and stops. A write error is logged
    once and ends the checkpointing (the service goes on)."""

    def __init__(self, path: Path, period_s: float = CHECKPOINT_PERIOD_S) -> None:
        self.path = path
        self.period_s = period_s
        self.written = 0
        self._pending: MapSnapshot | None = None
        self._cv = threading.Condition()
        self._closed = False
        self._png: dict[int, bytes] = {}
        self._thread = threading.Thread(target=self._run, name="vision-checkpoint", daemon=True)
        self._thread.start()

    def submit(self, snap: MapSnapshot) -> None:
        with self._cv:
            self._pending = snap
            self._cv.notify()

    def close(self, timeout_s: float = 5.0) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout=timeout_s)

    def _run(self) -> None:
        next_write = 0.0
        while True:
            with self._cv:
                while not self._closed and (self._pending is None or time.monotonic() < next_write):
                    wait = self.period_s if self._pending is None else next_write - time.monotonic()
                    if not self._cv.wait(timeout=max(wait, 0.0)) and self._pending is None:
                        touch(self.path)  # a steady map: keep the file fresh
                snap, self._pending = self._pending, None
                closed = self._closed
            if snap is not None:
                t0 = time.perf_counter()
                try:
                    write_snapshot(self.path, snap, self._png)
                except (OSError, CheckpointError) as exc:
                    log.warning("cannot write the vision map checkpoint %s: %s (no more checkpoints)", self.path, exc)
                    return
                self.written += 1
                next_write = time.monotonic() + self.period_s
                log.debug("map checkpoint: %d keyframes in %.0f ms", len(snap.images), (time.perf_counter() - t0) * 1e3)
            if closed:
                return
