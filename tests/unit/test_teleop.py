"""Teleop core: keys become commands with the project's signs; hover the moment no key refreshes an axis."""

from __future__ import annotations

import curses

import pytest

from services.ops.teleop import TeleopConfig, TeleopState


def test_keys_drive_axes_with_project_signs() -> None:
    st = TeleopState(TeleopConfig(tilt_fraction=0.3, vz_fraction=0.5, yaw_fraction=0.4))
    assert st.command(0.0).hover
    st.press(ord("w"), 0.0)
    st.press(ord("d"), 0.0)
    st.press(ord("r"), 0.0)
    st.press(ord("q"), 0.0)
    c = st.command(0.1)
    assert not c.hover and c.source == "teleop"
    assert (c.pitch, c.roll, c.vz, c.yaw_rate) == (0.3, 0.3, 0.5, 0.4)  # forward, right, up, counter-clockwise
    st.press(curses.KEY_DOWN, 0.2)
    st.press(curses.KEY_LEFT, 0.2)
    st.press(ord("f"), 0.2)
    st.press(ord("e"), 0.2)
    c = st.command(0.25)
    assert (c.pitch, c.roll, c.vz, c.yaw_rate) == (-0.3, -0.3, -0.5, -0.4)
    assert all(-1.0 <= v <= 1.0 for v in (c.pitch, c.roll, c.vz, c.yaw_rate))


def test_release_is_detected_by_missing_repeats() -> None:
    cfg = TeleopConfig(first_hold_s=0.6, repeat_hold_s=0.12)
    st = TeleopState(cfg)
    st.press(ord("w"), 0.0)
    assert not st.command(0.55).hover  # within the terminal's auto-repeat delay
    for k in range(10):  # auto-repeat at 30 Hz from 0.5 s
        st.press(ord("w"), 0.5 + k / 30)
    last = 0.5 + 9 / 30
    assert not st.command(last + 0.1).hover
    assert st.command(last + cfg.repeat_hold_s + 0.01).hover  # released: hover at once
    seqs = [st.command(1.0 + i).sequence for i in range(3)]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3


def test_verbs_quit_and_emergency_stop() -> None:
    st = TeleopState()
    assert st.press(ord("t"), 0.0) == "takeoff"
    assert st.press(ord("l"), 0.0) == "land"
    assert st.press(ord(" "), 0.0) == "emergency"
    assert st.press(ord("i"), 0.0) == "init"
    assert st.press(ord("x"), 0.0) == "quit"
    st.press(ord("w"), 0.0)
    st.stop_all()
    assert st.command(0.01).hover


@pytest.mark.parametrize("bad", [{"tilt_fraction": 1.5}, {"repeat_hold_s": 0.01}, {"first_hold_s": 0.05}])
def test_config_ranges(bad) -> None:
    with pytest.raises(ValueError):
        TeleopConfig(**bad)
