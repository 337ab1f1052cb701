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


def default_blueprint() -> rrb.Blueprint:
    """Camera and 3D world on the left, the time series on the right (secondary ones in tabs)."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=FRONT_CAMERA, name="front camera"),
                rrb.Spatial3DView(origin=WORLD, name="world (z up)"),
                row_shares=[1, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/error", name="position error vs truth [m]"),
                rrb.TimeSeriesView(origin="plots/altitude", name="altitude [m]"),
                rrb.TimeSeriesView(origin=NAVDATA_ATTITUDE, name="attitude [deg]"),
                rrb.TimeSeriesView(origin="plots/command", name="commands"),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin=NAVDATA_BATTERY, name="battery [%]"),
                    rrb.TimeSeriesView(origin=LINK_RATES, name="link rates"),
                    rrb.TimeSeriesView(origin="plots/fusion", name="fusion"),
                    rrb.TimeSeriesView(origin="plots/vision", name="vision"),
                    rrb.TimeSeriesView(origin="plots/control", name="control"),
                    rrb.TextLogView(origin="logs", name="events"),
                ),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=SAMPLE_TIMELINE),
        collapse_panels=True,
    )
