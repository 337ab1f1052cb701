"""The vision pipeline without the bus: TrackerCore + MapperCore on rendered college-room frames.

The paper's procedure end to end: keyframe 1 at the take-off pose, move 10 cm to the right, keyframe 2 (the mapper
initialises the map with the known baseline), then track a slow sideways/upwards move with a little yaw while the
tracker hands keyframe candidates to the mapper. With no navdata the map is level with yaw 0 at keyframe 1, so the
map frame is the world frame shifted to keyframe 1's camera centre: the tracked positions are compared with truth
directly (no alignment), which checks scale, gravity alignment and tracking at once.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.keyframe import KeyframeCandidate
from schemas.map_update import MapUpdate
from services.sim.renderer import Renderer
from services.sim.scene import load_scene
from services.vision.camera import FovCamera
from services.vision.core import TrackerCore
from services.vision.mapper_core import MapperCore
from services.vision.mapsync import pose_matrix
from services.vision.se3 import exp_so3

CAM = FovCamera.ardrone2_front()
DT_NS = 33_333_333


@pytest.fixture(scope="module")
def world():
    scene = load_scene("college-room")
    return scene, Renderer(scene, CAM)


def _pose(T0: np.ndarray, right_m: float, up_m: float = 0.0, yaw_rad: float = 0.0) -> np.ndarray:
    T = T0.copy()
    T[:3, 3] = T0[:3, 3] + T0[:3, :3] @ np.array([right_m, 0.0, 0.0]) + np.array([0.0, 0.0, up_m])
    T[:3, :3] = exp_so3([0.0, 0.0, yaw_rad]) @ T0[:3, :3]
    return T


def _send(c: KeyframeCandidate | None, mapper: MapperCore, core: TrackerCore) -> MapUpdate | None:
    """Through MessagePack both ways, as on the bus."""
    if c is None:
        return None
    up = mapper.on_candidate(decode(encode(c), KeyframeCandidate))
    if up is not None:
        up = decode(encode(up), MapUpdate)
        core.on_map(up)
    return up


def test_initialise_then_track_against_truth(world) -> None:
    scene, renderer = world
    rng = np.random.default_rng(0)
    T0 = scene.takeoff_camera_pose()
    core, mapper = TrackerCore(CAM), MapperCore(CAM)
    t = 0

    def frame(T: np.ndarray):
        nonlocal t
        t += DT_NS
        return core.on_frame(renderer.render(T, rng=rng), t, t // DT_NS)

    pose, _ = frame(T0)
    assert pose.quality == "lost" and pose.scale_status == "none"
    first = core.request_keyframe()
    assert first.ok and first.candidate is not None and first.candidate.reason == "init1", first.message
    assert _send(first.candidate, mapper, core) is None
    trails = 0
    for k in range(1, 11):  # the sideways move, 1 cm per frame; every 3rd frame goes to the mapper as a trail frame
        pose, trail = frame(_pose(T0, 0.01 * k))
        assert pose.quality == "lost" and pose.scale_status == "initialising"
        if trail is not None:
            assert trail.reason == "trail" and _send(trail, mapper, core) is None
            trails += 1
    assert trails == 3 and mapper.stats.trail_frames == 3
    second = core.request_keyframe()
    assert second.ok and second.wait_for_init and "10.0 cm" in second.message, second.message
    up = _send(second.candidate, mapper, core)
    assert up is not None and up.event == "init", up.message if up else None
    assert core.state == "tracking" and core.init_result is not None and core.init_result[0]
    assert len(up.point_ids) >= 100, len(up.point_ids)
    c1 = T0[:3, 3]
    kf2 = pose_matrix(_kf_pose(up, second.candidate.keyframe_id))
    scale_err = abs(np.linalg.norm(kf2[:3, 3]) - 0.10) / 0.10
    assert scale_err < 0.02, f"scale error {scale_err:.3%}"

    errors, rot_errors, candidates = [], [], 0
    for k in range(1, 46):  # 45 frames: 9 cm further right, 4.5 cm up, 3 degrees of yaw
        T_true = _pose(T0, 0.10 + 0.002 * k, 0.001 * k, math.radians(3.0) * k / 45)
        pose, cand = frame(T_true)
        assert pose.quality != "lost", f"lost at frame {k}"
        est = pose_matrix(pose.T_map_cam)
        errors.append(np.linalg.norm(est[:3, 3] - (T_true[:3, 3] - c1)))
        R_err = est[:3, :3].T @ T_true[:3, :3]
        rot_errors.append(math.degrees(math.acos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))))
        if cand is not None:
            candidates += 1
            up = _send(cand, mapper, core)
            assert up is not None and up.event == "keyframe"
        assert len(pose.tracked) == 4 * len(core.tracker.last_result.found.ids)
    rms = float(np.sqrt(np.mean(np.square(errors))))
    n_points = len(core.map.points)
    print(f"tracked 45 frames: position RMS {rms * 1000:.1f} mm, max {max(errors) * 1000:.1f} mm, rotation max "
          f"{max(rot_errors):.2f} deg, keyframe candidates {candidates}, map {n_points} points")  # fmt: skip
    assert rms < 0.01 and max(errors) < 0.02, errors
    assert max(rot_errors) < 0.5


def _kf_pose(up: MapUpdate, kf_id: int):
    from schemas.geometry import Pose, Quat, Vec3

    i = up.keyframe_ids.index(kf_id)
    x, y, z, qw, qx, qy, qz = up.keyframe_poses[7 * i : 7 * i + 7]
    return Pose(position=Vec3(x, y, z), orientation=Quat(qw, qx, qy, qz))


def test_keyframe_requests_without_frames_or_during_init_are_refused(world) -> None:
    scene, renderer = world
    core, mapper = TrackerCore(CAM), MapperCore(CAM)
    out = core.request_keyframe()
    assert not out.ok and "no video frame" in out.message
    T0 = scene.takeoff_camera_pose()
    core.on_frame(renderer.render(T0), DT_NS, 1)
    first = core.request_keyframe()
    assert first.ok
    # A second keyframe that reaches a mapper which never saw the first: refused with the reason.
    core.on_frame(renderer.render(_pose(T0, 0.10)), 2 * DT_NS, 2)
    second = core.request_keyframe()
    assert second.ok and second.candidate is not None
    assert not core.request_keyframe().ok  # waiting for the mapper's answer
    up = _send(second.candidate, mapper, core)
    assert up is not None and up.event == "init_failed" and "without a first" in up.message
    assert core.state == "no_map" and core.init_result is not None and not core.init_result[0]
    # Start over properly, but rotate instead of moving sideways: the mapper refuses, the tracker starts over.
    core.on_frame(renderer.render(T0), 3 * DT_NS, 3)
    first = core.request_keyframe()
    assert first.ok and _send(first.candidate, mapper, core) is None
    core.on_frame(renderer.render(_pose(T0, 0.0, 0.0, math.radians(4.0))), 4 * DT_NS, 4)
    up = _send(core.request_keyframe().candidate, mapper, core)
    assert up is not None and up.event == "init_failed" and up.message, up
    assert core.state == "no_map"


def test_a_restarted_first_keyframe_drops_an_unfinished_initialisation(world) -> None:
    """The control's init manoeuvre failed after its first keyframe (e.g. the baseline check): its next attempt's
    first keyframe, asked with `restart`, is a first keyframe again, not the second of the unfinished one."""
    scene, renderer = world
    core = TrackerCore(CAM)
    T0 = scene.takeoff_camera_pose()
    core.on_frame(renderer.render(T0), DT_NS, 1)
    stale = core.request_keyframe()
    assert stale.ok and stale.candidate is not None and core.state == "init1"
    core.on_frame(renderer.render(_pose(T0, 0.05)), 2 * DT_NS, 2)
    again = core.request_keyframe(restart=True)
    assert again.ok and again.candidate is not None and "first keyframe" in again.message
    assert again.candidate.reason == "init1" and again.candidate.keyframe_id != stale.candidate.keyframe_id
    assert core.state == "init1"
    core.on_frame(renderer.render(_pose(T0, 0.15)), 3 * DT_NS, 3)
    second = core.request_keyframe()  # without restart: the second keyframe, as before
    assert second.ok and second.candidate is not None and second.candidate.reason == "init2"
    assert not core.request_keyframe(restart=True).ok  # while the mapper initialises, restart changes nothing


def test_the_fusion_prior_is_the_filter_state_in_this_map_at_the_frame_time() -> None:
    """`TrackerCore.fusion_prior`: `FusionState.T_map_cam` extrapolated to the frame's sample time with the state's
    map velocity and yaw rate; none for another map or a state too far away in time. A keyframe candidate needs
    the filter's agreement while it fuses vision."""
    from schemas.fusion_state import FusionState
    from schemas.geometry import StateVector

    core = TrackerCore(CAM)
    T = np.eye(4)
    T[:3, 3] = (0.1, -0.2, 0.3)
    st = FusionState(t_sample_ns=1_000_000_000, state=StateVector(yaw_rate=0.5), map_reset_counter=0,
                     T_map_cam=T.ravel().tolist(), v_map_cam=[0.2, 0.0, -0.1], vision_used=True)  # fmt: skip
    core.on_fusion(st)
    P = core.fusion_prior(1_100_000_000)  # 0.1 s later
    assert P is not None
    assert np.allclose(P[:3, 3], (0.12, -0.2, 0.29))
    assert math.isclose(math.atan2(P[1, 0], P[0, 0]), 0.05, abs_tol=1e-9)
    assert core.fusion_prior(1_000_000_000 + 400_000_000) is None  # 0.4 s: too far
    core.map.reset_counter = 1
    assert core.fusion_prior(1_000_000_000) is None  # another map
    core.map.reset_counter = 0
    near, far = T.copy(), T.copy()
    near[:3, 3] += (0.05, 0.0, 0.0)
    far[:3, 3] += (0.15, 0.0, 0.0)
    assert core._agrees_with_filter(near, T) and not core._agrees_with_filter(far, T)
    core.on_fusion(msgspec.structs.replace(st, vision_used=False))
    assert core._agrees_with_filter(far, T)  # navdata alone: nothing to agree with
