"""The simulator's fast navdata option writer: the same bytes (and errors) as the generic dataclass pack."""

from __future__ import annotations

import dataclasses
import math
import struct

import pytest

from services.link import navdata as nd
from services.sim.drone import SimDrone
from services.sim.model import SimModel
from services.sim.option_writer import OptionWriter
from services.sim.wire import zero_option

MAGNETO_FIELDS = ("mx", "my", "mz", "magneto_raw", "heading_unwrapped", "magneto_calibration_ok")


def _generic(cls: type[nd._StructOption], **fields: object) -> bytes:
    option: nd._StructOption = dataclasses.replace(cls.unpack(zero_option(cls.TAG)), **fields)
    return option.pack()


@pytest.mark.parametrize(
    "values",
    [
        (-3, 250, 7, (1.5, -2.25, 1e-40), 179.9, 1),  # a float32 subnormal
        (0, 0, 0, (0.0, -0.0, 3.4e38), -1e-3, 0),
        (1, 2, 3, (math.inf, -math.inf, 0.1), math.nan, 1),  # infinities; a NaN takes the generic path
        (1, 2, 3, (math.nan, 0.0, 0.0), 0.0, 1),
    ],
)
def test_writer_bytes_equal_the_generic_pack(values):
    writer = OptionWriter(nd.Magneto, MAGNETO_FIELDS)
    expected = _generic(nd.Magneto, **dict(zip(MAGNETO_FIELDS, values, strict=True)))
    assert writer.pack(*values) == expected
    assert len(expected) == nd.Magneto.SIZE


def test_a_signalling_nan_keeps_its_bits_as_in_the_generic_pack():
    (snan,) = struct.unpack("<d", struct.pack("<Q", 0x7FF0_0000_0000_0001 | (0x12345 << 29)))
    writer = OptionWriter(nd.EulerAngles, ("theta_a", "phi_a"))
    assert writer.pack(snan, 1.0) == _generic(nd.EulerAngles, theta_a=snan, phi_a=1.0)


def test_unpackable_values_raise_the_generic_navdata_error():
    writer = OptionWriter(nd.Altitude, ("altitude_vision", "altitude_vz"))
    with pytest.raises(nd.NavdataError):
        writer.pack(2**40, 0.0)  # int32 overflow
    with pytest.raises(nd.NavdataError):
        writer.pack(1, 1e39)  # beyond float32
    with pytest.raises(nd.NavdataError):
        OptionWriter(nd.PhysMeasures, ("phys_accs",)).pack((1.0, 2.0))  # 2 of 3 items
    with pytest.raises(TypeError, match="takes 2 values"):
        writer.pack(1)
    with pytest.raises(ValueError, match="no field"):
        OptionWriter(nd.Altitude, ("altitude_nope",))


def test_model_options_equal_the_generic_construction_in_flight():
    """Every option the model fills, on a flying drone: parsed back, the fields hold the navdata values."""
    drone = SimDrone(seed=5)
    model = SimModel(drone, renderer=None)
    t = 0.0
    while t < 6.0:
        model.advance(t)
        model.on_at_traffic(t)
        model.on_ref(0x11540000 | (1 << 9), t)
        model.on_pcmd(1, 0.1, -0.05, 0.0, 0.2, t)
        t += 1 / 30
    model.advance(t)
    v = model._values(t)
    assert model.option(nd.OptionTag.DEMO, t) == nd.Demo(
        ctrl_state=v.ctrl_state, vbat_flying_percentage=v.battery_percent, theta=v.theta_mdeg, phi=v.phi_mdeg,
        psi=v.psi_mdeg, altitude=v.altitude_mm, vx=v.vx_mm_s, vy=v.vy_mm_s, vz=v.vz_mm_s, num_frames=0,
        detection_raw=bytes(nd.Demo.SIZE - 44),
    ).pack()  # fmt: skip
    assert v.altitude_mm > 500 and v.phi_mdeg != 0.0
    assert model.option(nd.OptionTag.MAGNETO, t) == _generic(
        nd.Magneto, mx=v.magneto_counts[0], my=v.magneto_counts[1], mz=v.magneto_counts[2],
        magneto_raw=v.magneto_mg, magneto_rectified=v.magneto_rectified_mg, magneto_offset=v.magneto_offset_mg,
        heading_unwrapped=v.heading_magneto_unwrapped_deg, heading_gyro_unwrapped=v.heading_gyro_unwrapped_deg,
        heading_fusion_unwrapped=v.heading_fusion_unwrapped_deg, magneto_calibration_ok=v.magneto_calibration_ok,
    )  # fmt: skip
    assert model.option(nd.OptionTag.ALTITUDE, t) == _generic(
        nd.Altitude, altitude_vision=v.altitude_mm, altitude_vz=v.altitude_vz_mm_s, altitude_ref=v.altitude_ref_mm,
        altitude_raw=v.altitude_raw_mm,
    )  # fmt: skip
    assert model.option(nd.OptionTag.PHYS_MEASURES, t) == _generic(
        nd.PhysMeasures, phys_accs=v.phys_accs_mg, phys_gyros=v.phys_gyros_deg_s
    )
    assert model.option(nd.OptionTag.VISION, t) is None  # left to the server's zero option
