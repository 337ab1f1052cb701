"""`[vision.camera]` of the deployment file: which front-camera calibration the tracker and the mapper use.

Role: plain data. Either a calibration file written by `dronestab vision calibrate` (`file`, with `model` fov or
radtan: the same as `dronestab vision --camera FILE --camera-model MODEL`), or PTAM's FOV parameters inline
(`fov_normalised` + `resolution_px`), or neither: tum_ardrone's AR.Drone 2 calibration (services/vision/camera.py).
The file is checked to exist when the config is built, and read (so a bad calibration fails) by `build()`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from services.vision.camera import ARDRONE2_FRONT_NORMALISED, ARDRONE2_FRONT_SIZE_PX, FovCamera, PinholeRadTanCamera


class CameraConfigError(ValueError):
    """The camera section names a missing file or inconsistent inline values."""


@dataclass(frozen=True)
class CameraConfig:
    """The front camera's model. Units: normalised FOV parameters are fractions of the image size; omega in rad."""

    file: Path | None = None  # a `dronestab vision calibrate` file (EuRoC sensor.yaml); None: not from a file
    model: Literal["fov", "radtan"] = "fov"  # which model of `file` (fov needs a file calibrated with --model fov)
    # PTAM's ATAN parameters (fx, fy, cx, cy normalised by the image size, omega [rad]) when `file` is None
    fov_normalised: tuple[float, float, float, float, float] = ARDRONE2_FRONT_NORMALISED
    resolution_px: tuple[int, int] = ARDRONE2_FRONT_SIZE_PX  # [px] width, height of the video

    def __post_init__(self) -> None:
        if self.file is not None and not Path(self.file).is_file():
            raise CameraConfigError(f'file = "{self.file}": no such calibration file')
        if self.model not in ("fov", "radtan"):
            raise CameraConfigError(f"model = {self.model!r} must be fov or radtan")
        w, h = self.resolution_px
        if not (16 <= w <= 8192 and 16 <= h <= 8192):
            raise CameraConfigError(f"resolution_px = {self.resolution_px} must be in [16, 8192] px per side")
        fx, fy, _cx, _cy, omega = self.fov_normalised
        if not (fx > 0 and fy > 0 and 0 <= omega < 3.1):
            raise CameraConfigError(f"fov_normalised = {self.fov_normalised}: fx, fy > 0 and omega in [0, 3.1) rad")

    def build(self) -> FovCamera | PinholeRadTanCamera:
        """The camera model (reads and checks the calibration file; ValueError/OSError if it is unusable)."""
        if self.file is not None:
            from services.vision.calibrate import load_calibration

            return load_calibration(self.file, fov=self.model == "fov")
        return FovCamera.from_normalised(*self.resolution_px, *self.fov_normalised)
