"""Entity paths of the rerun recording and the default layout (blueprint) the viewer opens with.

Role: the one place that names what the bridge (`services/viewer/bridge.py`) logs, so tests, the blueprint and
anyone reading a `.rrd` back agree on the paths. Imported by the bridge's logging thread at start-up only.

Layout of the recording (timelines: `sample_time`, the message's `t_sample_ns`; `log_time`, added by rerun when the
bridge logs):
- `world/...`   3D, world frame z up: map points, keyframe frusta, fused / predicted / true body poses,
  trajectories, covariance ellipsoid, the tracked camera.
- `camera/<front|bottom>` the video (an H.264 `VideoStream`, or decoded grey `Image`s); `.../features` the
  tracked features drawn on it.
- `plots/...`   time series; `logs/...` text events (state changes, link errors).
With several drones in one recording each drone's tree sits under `<drone_id>/` (`drone_prefix`), one tab each.
"""

from __future__ import annotations

from typing import Final

import rerun.blueprint as rrb

SAMPLE_TIMELINE: Final = "sample_time"  # [timestamp] t_sample_ns of each message
"""The timeline every message is logged on (rerun adds its own `log_time` beside it)."""

WORLD: Final = "world"
MAP_POINTS: Final = "world/map/points"
MAP_KEYFRAMES: Final = "world/map/keyframes"  # frusta as line strips, T_map_cam of each keyframe
FUSION_BODY: Final = "world/fusion/body"  # filtered pose at t_sample_ns
FUSION_PREDICTED: Final = "world/fusion/predicted"  # predicted pose, logged at its own time t_predicted_ns
FUSION_TRAJECTORY: Final = "world/fusion/trajectory"
FUSION_COVARIANCE: Final = "world/fusion/covariance"  # position covariance ellipsoid (ELLIPSOID_SIGMAS)
TRUTH_BODY: Final = "world/truth/body"
TRUTH_TRAJECTORY: Final = "world/truth/trajectory"
VISION_CAMERA: Final = "world/vision/camera"  # T_map_cam of the last visual pose, drawn as a pinhole frustum

CAMERA_PREFIX: Final = "camera"


def camera_entity(camera: str) -> str:
    """The video entity of one camera ('front' or 'bottom')."""
    return f"{CAMERA_PREFIX}/{camera}"


def features_entity(camera: str) -> str:
    """Tracked features (2D points, pixels) drawn over a camera's video."""
    return f"{camera_entity(camera)}/features"


FRONT_CAMERA: Final = camera_entity("front")

ERROR_POSITION: Final = "plots/error/position_m"  # filtered - truth: x, y, z, |e| [m]
ERROR_PREDICTED: Final = "plots/error/predicted_m"  # predicted - truth at t_predicted_ns: |e| [m]
FUSION_SIGMA: Final = "plots/fusion/sigma_m"  # sqrt of the position covariance diagonal [m]
FUSION_VELOCITY: Final = "plots/fusion/velocity_mps"  # world frame [m/s]
ALTITUDE_NAVDATA: Final = "plots/altitude/navdata_m"  # ultrasound altitude [m]
ALTITUDE_FUSION: Final = "plots/altitude/fusion_m"
ALTITUDE_TRUTH: Final = "plots/altitude/truth_m"
NAVDATA_BATTERY: Final = "plots/navdata/battery_pct"
NAVDATA_ATTITUDE: Final = "plots/navdata/attitude_deg"  # roll, pitch, yaw [deg] (degrees for reading only)
NAVDATA_VELOCITY: Final = "plots/navdata/v_body_mps"
COMMAND_FRACTIONS: Final = "plots/command/fractions"  # roll, pitch, yaw_rate, vz in [-1, 1] (0 when hovering)
COMMAND_HOVER: Final = "plots/command/hover"  # 1 = firmware hover requested
CONTROL_ERROR: Final = "plots/control/error"  # xy [m], z [m], yaw [rad]
LINK_RATES: Final = "plots/link/rates"  # navdata [Hz], video [fps]
VISION_INLIERS: Final = "plots/vision/inliers"  # inliers, attempted
VISION_QUALITY: Final = "plots/vision/quality"  # 2 good, 1 poor, 0 lost
MAP_SIZE: Final = "plots/vision/map_size"  # points, keyframes

LOG_NAVDATA: Final = "logs/navdata"
LOG_LINK: Final = "logs/link"
LOG_CONTROL: Final = "logs/control"
LOG_VISION: Final = "logs/vision"


def drone_prefix(drone_id: str) -> str:
    """The entity-path root of one drone in a several-drone recording (`dronestab view --drone-id d2 --drone-id d3`
    or `--all`): every path above under `<drone_id>/` (`d2/world/truth/body`). A one-drone recording has none."""
    return drone_id


def _drone_layout(prefix: str, name: str | None = None) -> rrb.Horizontal:
    """One drone's views; `prefix` "" for the paths as they are, else the drone's root."""

    def at(path: str) -> str:
        return f"/{prefix}/{path}" if prefix else path

    return rrb.Horizontal(
        rrb.Vertical(
            rrb.Spatial2DView(origin=at(FRONT_CAMERA), name="front camera"),
            rrb.Spatial3DView(origin=at(WORLD), name="world (z up)"),
            row_shares=[1, 1],
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(origin=at("plots/error"), name="position error vs truth [m]"),
            rrb.TimeSeriesView(origin=at("plots/altitude"), name="altitude [m]"),
            rrb.TimeSeriesView(origin=at(NAVDATA_ATTITUDE), name="attitude [deg]"),
            rrb.TimeSeriesView(origin=at("plots/command"), name="commands"),
            rrb.Tabs(
                rrb.TimeSeriesView(origin=at(NAVDATA_BATTERY), name="battery [%]"),
                rrb.TimeSeriesView(origin=at(LINK_RATES), name="link rates"),
                rrb.TimeSeriesView(origin=at("plots/fusion"), name="fusion"),
                rrb.TimeSeriesView(origin=at("plots/vision"), name="vision"),
                rrb.TimeSeriesView(origin=at("plots/control"), name="control"),
                rrb.TextLogView(origin=at("logs"), name="events"),
            ),
        ),
        column_shares=[3, 2],
        name=name,
    )


def default_blueprint() -> rrb.Blueprint:
    """Camera and 3D world on the left, the time series on the right (secondary ones in tabs)."""
    return rrb.Blueprint(_drone_layout(""), rrb.TimePanel(timeline=SAMPLE_TIMELINE), collapse_panels=True)


def drones_blueprint(drone_ids: list[str]) -> rrb.Blueprint:
    """Several drones: one tab per drone, each the one-drone layout under `drone_prefix(id)`."""
    tabs = [_drone_layout(drone_prefix(d), name=d) for d in drone_ids]
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline=SAMPLE_TIMELINE), collapse_panels=True)
