"""mapper_core.altimeter_scale: the map's scale from the altimeter's climb between the init keyframes — for a steep
move always, for a flat one (a wind carried the drone sideways) only when the images fix the direction well enough
that the scale's error stays small; never for a climb whose sign the map contradicts or that is too small."""

from __future__ import annotations

import numpy as np
import pytest

from services.vision.mapper_core import ALTIMETER_MIN_CLIMB_M, altimeter_scale


def _unit(v: list[float]) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


def test_a_steep_climb_fixes_the_scale_whatever_the_sideways_reading():
    # The filter read 10 cm right + 15 cm up; the map's direction climbs at 0.8: the true baseline is 0.15 / 0.8.
    delta = np.array([0.0, -0.10, 0.15])
    u = _unit([0.0, -0.6, 0.8])
    f = altimeter_scale(delta, u, direction_sigma_deg=5.0)
    assert f is not None
    assert f * np.linalg.norm(delta) == pytest.approx(0.15 / 0.8)


def test_a_flat_move_needs_a_well_fixed_direction():
    # The wind carried the drone 0.9 m left while it climbed 25 cm; the filter saw 10 cm right + 25 cm up.
    delta = np.array([0.0, -0.10, 0.25])
    u = _unit([0.0, 0.9, 0.25])  # u_z = 0.27 < ALTIMETER_MIN_DIRECTION_Z
    good = altimeter_scale(delta, u, direction_sigma_deg=0.3)
    assert good is not None
    assert good * np.linalg.norm(delta) == pytest.approx(0.25 / u[2])  # |true move| = 0.934 m
    assert altimeter_scale(delta, u, direction_sigma_deg=1.5) is None  # 3 x sin(1.5 deg) / 0.27 = 29 % > 10 %
    assert altimeter_scale(delta, u, direction_sigma_deg=float("nan")) is None


def test_no_scale_from_a_contradicted_or_too_small_climb():
    u = _unit([0.0, -0.6, 0.8])
    assert altimeter_scale(np.array([0.0, -0.1, -0.15]), u, 0.1) is None  # the map climbs, the altimeter sank
    small = ALTIMETER_MIN_CLIMB_M * 0.5
    assert altimeter_scale(np.array([0.0, -0.1, small]), u, 0.1) is None
