"""`link/status`: the link's health, about once a second: connection, rates, error counters, clock offset."""

from __future__ import annotations

from typing import Annotated, Literal

from schemas.base import Message, doc


class LinkStatus(Message, frozen=True, kw_only=True):
    """Counters are totals since the link started; rates are over the last status period."""

    drone_address: Annotated[str, doc("IPv4 address of the drone (or simulator)")] = ""
    connected: Annotated[bool, doc("navdata arrived within the last second")] = False
    navdata_mode: Annotated[Literal["none", "bootstrap", "demo", "full"], doc("what the drone sends")] = "none"
    navdata_rate_hz: Annotated[float, doc("[Hz] accepted navdata packets per second")] = 0.0
    video_fps: Annotated[float, doc("[1/s] video access units per second")] = 0.0
    video_connected: Annotated[bool, doc("the TCP video stream is connected")] = False
    navdata_packets: Annotated[int, doc("navdata packets accepted")] = 0
    navdata_bad: Annotated[int, doc("navdata packets dropped as malformed (magic, checksum, truncation)")] = 0
    navdata_stale: Annotated[int, doc("navdata packets dropped as stale or duplicate sequence numbers")] = 0
    navdata_resets: Annotated[int, doc("sequence resets recovered (drone reboot or reconnect)")] = 0
    navdata_retriggers: Annotated[int, doc("navdata trigger datagrams sent after silence")] = 0
    video_records: Annotated[int, doc("PaVE records received")] = 0
    video_garbage_bytes: Annotated[int, doc("bytes skipped while resynchronising the PaVE stream")] = 0
    video_reconnects: Annotated[int, doc("TCP video reconnections")] = 0
    commands_sent: Annotated[int, doc("AT datagrams sent")] = 0
    hover_fallbacks: Annotated[int, doc("sender ticks that sent hover because the command was stale/absent")] = 0
    commands_rejected: Annotated[int, doc("control/command messages rejected (bad payload)")] = 0
    clock_offset_ns: Annotated[int, doc("[ns] estimated bus_clock - drone_clock")] = 0
    command_send_latency_ms: Annotated[
        float | None, doc("[ms] median control/command publication (t_pub_ns) to its first PCMD sent, last 512")
    ] = None
    last_error: Annotated[str, doc("last error seen, empty if none")] = ""
