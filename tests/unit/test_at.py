"""AT command codec (services/link/at.py): golden strings from the spec, safety checks, datagram packing,
parse(encode(x)) round trip and parser fuzzing."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.link.at import (
    MAX_DATAGRAM_BYTES,
    REF_BASE,
    REF_SELECT_EMERGENCY,
    REF_START_TAKEOFF,
    AtCommand,
    AtEncoder,
    CtrlMode,
    PcmdFlag,
    float_to_int32,
    int32_to_float,
    pack_datagrams,
    parse_at_datagram,
)
from services.link.errors import AtEncodeError, AtParseError, LinkProtocolError

# --- float encoding ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "expected"),
    [(0.5, 1056964608), (-0.8, -1085485875), (1.0, 1065353216), (-1.0, -1082130432), (0.0, 0)],
)
def test_float_to_int32_spec_values(value: float, expected: int) -> None:
    assert float_to_int32(value) == expected
    assert int32_to_float(expected) == struct.unpack("<f", struct.pack("<f", value))[0]


def test_float_to_int32_rejects_values_beyond_float32() -> None:
    with pytest.raises(AtEncodeError):
        float_to_int32(1e39)


def test_int32_to_float_accepts_unsigned_reading_and_rejects_wider_values() -> None:
    assert int32_to_float(-1085485875) == int32_to_float(-1085485875 + 2**32)
    for bad in (2**32, -(2**31) - 1):
        with pytest.raises(AtParseError):
            int32_to_float(bad)


def test_ref_constants_match_the_spec() -> None:
    assert sum(1 << bit for bit in (18, 20, 22, 24, 28)) == REF_BASE == 290717696
    assert REF_SELECT_EMERGENCY == 256
    assert REF_START_TAKEOFF == 512
    assert (int(PcmdFlag.PROGRESSIVE), int(PcmdFlag.COMBINED_YAW), int(PcmdFlag.ABSOLUTE_CONTROL)) == (1, 2, 4)
    assert (CtrlMode.CFG_GET, CtrlMode.ACK, CtrlMode.CUSTOM_CFG_GET) == (4, 5, 6)
    assert MAX_DATAGRAM_BYTES == 1024


# --- golden command strings -------------------------------------------------------------------------------------


def test_takeoff_on_a_fresh_encoder() -> None:
    assert AtEncoder().ref(takeoff=True) == "AT*REF=1,290718208\r"


def test_land_and_emergency_values() -> None:
    enc = AtEncoder()
    assert enc.ref(takeoff=False) == "AT*REF=1,290717696\r"
    assert enc.ref(takeoff=False, emergency=True) == "AT*REF=2,290717952\r"
    assert enc.ref(takeoff=True, emergency=True) == "AT*REF=3,290718464\r"


def test_pcmd_line() -> None:
    line = AtEncoder().pcmd(PcmdFlag.PROGRESSIVE, -0.8, 0.5, 1.0, -1.0)
    assert line == "AT*PCMD=1,1,-1085485875,1056964608,1065353216,-1082130432\r"


def test_pcmd_accepts_ints_and_plain_int_flags() -> None:
    assert AtEncoder().pcmd(3, 0, 1, -1, 0.0) == "AT*PCMD=1,3,0,1065353216,-1082130432,0\r"


def test_hover_is_flag_zero_with_zero_args() -> None:
    enc = AtEncoder()
    assert enc.hover() == "AT*PCMD=1,0,0,0,0,0\r"
    assert enc.pcmd(PcmdFlag.HOVER, 0.0, 0.0, 0.0, 0.0) == "AT*PCMD=2,0,0,0,0,0\r"


def test_pcmd_mag_line() -> None:
    flag = PcmdFlag.PROGRESSIVE | PcmdFlag.ABSOLUTE_CONTROL
    line = AtEncoder().pcmd_mag(flag, 0.5, -0.8, 0.0, 1.0, -1.0, 0.5)
    assert line == "AT*PCMD_MAG=1,5,1056964608,-1085485875,0,1065353216,-1082130432,1056964608\r"


def test_simple_commands() -> None:
    enc = AtEncoder()
    assert enc.ftrim() == "AT*FTRIM=1\r"
    assert enc.calib() == "AT*CALIB=2,0\r"
    assert enc.calib(1) == "AT*CALIB=3,1\r"
    assert enc.comwdg() == "AT*COMWDG=4\r"
    assert enc.ctrl(CtrlMode.ACK) == "AT*CTRL=5,5,0\r"
    assert enc.ctrl(CtrlMode.CFG_GET) == "AT*CTRL=6,4,0\r"


def test_config_quoting() -> None:
    enc = AtEncoder()
    assert enc.config("general:navdata_demo", "TRUE") == 'AT*CONFIG=1,"general:navdata_demo","TRUE"\r'
    assert enc.config("control:euler_angle_max", "0.21") == 'AT*CONFIG=2,"control:euler_angle_max","0.21"\r'
    assert enc.config("leds:leds_anim", "3,1073741824,2") == 'AT*CONFIG=3,"leds:leds_anim","3,1073741824,2"\r'
    assert enc.config("custom:session_desc", "") == 'AT*CONFIG=4,"custom:session_desc",""\r'


def test_config_ids() -> None:
    line = AtEncoder().config_ids("0a1b2c3d", "00000000", "DEADBEEF")
    assert line == 'AT*CONFIG_IDS=1,"0a1b2c3d","00000000","DEADBEEF"\r'


def test_sequence_increments_and_reset_restarts_at_one() -> None:
    enc = AtEncoder()
    assert enc.next_seq == 1
    for expected in range(1, 6):
        assert enc.comwdg() == f"AT*COMWDG={expected}\r"
    assert enc.next_seq == 6
    enc.reset()
    assert enc.next_seq == 1
    assert enc.ref(takeoff=True) == "AT*REF=1,290718208\r"


# --- safety -----------------------------------------------------------------------------------------------------

_BAD_FRACTIONS = [1.0001, -1.0000001, 2.0, -7, math.nan, math.inf, -math.inf, True, "0.5", None]


@pytest.mark.parametrize("bad", _BAD_FRACTIONS, ids=repr)
@pytest.mark.parametrize("position", range(4))
def test_pcmd_rejects_out_of_range_or_non_finite(bad: object, position: int) -> None:
    enc = AtEncoder()
    args: list[object] = [0.0, 0.0, 0.0, 0.0]
    args[position] = bad
    with pytest.raises(AtEncodeError):
        enc.pcmd(PcmdFlag.PROGRESSIVE, *args)  # type: ignore[arg-type]
    assert enc.next_seq == 1, "a rejected command must not consume a sequence number"


@pytest.mark.parametrize("bad", _BAD_FRACTIONS, ids=repr)
@pytest.mark.parametrize("position", range(6))
def test_pcmd_mag_rejects_out_of_range_or_non_finite(bad: object, position: int) -> None:
    enc = AtEncoder()
    args: list[object] = [0.0] * 6
    args[position] = bad
    with pytest.raises(AtEncodeError):
        enc.pcmd_mag(PcmdFlag.PROGRESSIVE, *args)  # type: ignore[arg-type]
    assert enc.next_seq == 1


@pytest.mark.parametrize("flag", [-1, 8, 255, 1.0, True])
def test_pcmd_rejects_unknown_flag_bits(flag: object) -> None:
    with pytest.raises(AtEncodeError):
        AtEncoder().pcmd(flag, 0.0, 0.0, 0.0, 0.0)  # type: ignore[arg-type]


def test_encode_error_is_a_link_protocol_error_and_value_error() -> None:
    with pytest.raises(LinkProtocolError):
        AtEncoder().pcmd(1, math.nan, 0, 0, 0)
    with pytest.raises(ValueError):
        AtEncoder().pcmd(1, 1.5, 0, 0, 0)


@pytest.mark.parametrize("bad", ['a"b', "a\rb", "a\nb", "a\0b", "caf\u00e9", "tab\there", "\x7f"])
def test_config_rejects_strings_that_break_quoting(bad: str) -> None:
    enc = AtEncoder()
    with pytest.raises(AtEncodeError):
        enc.config("general:navdata_demo", bad)
    with pytest.raises(AtEncodeError):
        enc.config(f"general:{bad}", "TRUE")
    with pytest.raises(AtEncodeError):
        enc.config_ids(bad, "00000000", "00000000")
    assert enc.next_seq == 1


@pytest.mark.parametrize("key", ["navdata_demo", ":x", "general:", ""])
def test_config_key_needs_section_and_name(key: str) -> None:
    with pytest.raises(AtEncodeError):
        AtEncoder().config(key, "TRUE")


@pytest.mark.parametrize("ident", ["0000000", "000000000", "0000000g", " 0000000", 12345678])
def test_config_ids_must_be_8_hex_digits(ident: object) -> None:
    for position in range(3):
        ids: list[object] = ["00000000"] * 3
        ids[position] = ident
        with pytest.raises(AtEncodeError):
            AtEncoder().config_ids(*ids)  # type: ignore[arg-type]


def test_command_longer_than_a_datagram_is_refused_by_the_encoder() -> None:
    enc = AtEncoder()
    with pytest.raises(AtEncodeError):
        enc.config("userbox:userbox_cmd", "x" * MAX_DATAGRAM_BYTES)
    assert enc.next_seq == 1


@pytest.mark.parametrize(("mode", "arg"), [(-1, 0), (5, 2**31), (True, 0), (5, "0")])
def test_ctrl_validates_ints(mode: object, arg: object) -> None:
    with pytest.raises(AtEncodeError):
        AtEncoder().ctrl(mode, arg)  # type: ignore[arg-type]


# --- datagram packing -------------------------------------------------------------------------------------------


def test_pack_nothing() -> None:
    assert pack_datagrams([]) == []


def test_pack_small_commands_share_one_datagram() -> None:
    enc = AtEncoder()
    commands = [enc.ref(takeoff=True), enc.pcmd(1, 0.1, 0.2, 0.3, 0.4), enc.comwdg()]
    assert pack_datagrams(commands) == ["".join(commands).encode("ascii")]


def test_pack_exactly_1024_bytes_fits_and_1025_splits() -> None:
    filler = 'AT*CONFIG=1,"a:b","'
    one = filler + "x" * (512 - len(filler) - 2) + '"\r'
    assert len(one) == 512
    assert pack_datagrams([one, one]) == [(one + one).encode()]
    longer = one[:-2] + 'y"\r'
    assert len(longer) == 513
    assert pack_datagrams([one, longer]) == [one.encode(), longer.encode()]


def test_pack_rejects_a_single_command_over_1024_bytes() -> None:
    huge = 'AT*CONFIG=1,"a:b","' + "x" * 1100 + '"\r'
    with pytest.raises(AtEncodeError):
        pack_datagrams(["AT*COMWDG=1\r", huge])


@pytest.mark.parametrize("bad", ["AT*COMWDG=1", "AT*COMWDG=1\n", 'AT*CONFIG=1,"a:b","\u00e9"\r'])
def test_pack_rejects_unterminated_or_non_ascii(bad: str) -> None:
    with pytest.raises(AtEncodeError):
        pack_datagrams([bad])


def _greedy_count(lengths: list[int]) -> int:
    count, used = 0, MAX_DATAGRAM_BYTES + 1
    for n in lengths:
        if used + n > MAX_DATAGRAM_BYTES:
            count, used = count + 1, 0
        used += n
    return count


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=980), max_size=40))
def test_pack_respects_limit_never_splits_and_is_minimal(value_lengths: list[int]) -> None:
    enc = AtEncoder()
    commands = [enc.config("userbox:userbox_cmd", "x" * n) for n in value_lengths]
    datagrams = pack_datagrams(commands)
    assert b"".join(datagrams) == "".join(commands).encode()
    assert all(0 < len(d) <= MAX_DATAGRAM_BYTES for d in datagrams)
    assert all(d.endswith(b"\r") for d in datagrams)
    parsed = [parse_at_datagram(d) for d in datagrams]
    assert all(p.malformed == 0 for p in parsed)
    assert [c.seq for p in parsed for c in p.commands] == list(range(1, len(commands) + 1))
    # In-order packing cannot do better than greedy filling.
    assert len(datagrams) == _greedy_count([len(c) for c in commands])


# --- parser -----------------------------------------------------------------------------------------------------


def test_parse_typical_datagram() -> None:
    result = parse_at_datagram(b'AT*REF=7,290718208\rAT*PCMD=8,1,0,-1085485875,0,0\rAT*CONFIG=9,"a:b","c,d"\r')
    assert result.malformed == 0
    assert result.commands == (
        AtCommand("REF", 7, (290718208,)),
        AtCommand("PCMD", 8, (1, 0, -1085485875, 0, 0)),
        AtCommand("CONFIG", 9, ("a:b", "c,d")),
    )
    assert result.commands[1].float_arg(2) == pytest.approx(-0.8)
    assert result.commands[0].int_arg(0) == 290718208


def test_parse_accepts_lf_crlf_and_stray_nuls() -> None:
    result = parse_at_datagram(b"\0AT*COMWDG=1\nAT*FTRIM=2\r\n\0\0AT*REF=3,0\0AT*CTRL=4,5,0")
    assert result.malformed == 0
    assert [(c.name, c.seq) for c in result.commands] == [("COMWDG", 1), ("FTRIM", 2), ("REF", 3), ("CTRL", 4)]


def test_parse_tolerates_a_trailing_comma_and_unknown_commands() -> None:
    result = parse_at_datagram(b"AT*FTRIM=5,\rAT*PMODE=6,2\rAT*MISC=7,2,20,2000,3000\rAT*LED=8,1,1056964608,2\r")
    assert result.malformed == 0
    assert result.commands[0] == AtCommand("FTRIM", 5, ())
    assert [c.name for c in result.commands] == ["FTRIM", "PMODE", "MISC", "LED"]


def test_parse_node_style_seq_zero_and_unsigned_args() -> None:
    result = parse_at_datagram(b"AT*REF=0,512\rAT*PCMD=1,1,4294967295,0,0,0\r")
    assert result.malformed == 0
    assert result.commands[0] == AtCommand("REF", 0, (512,))
    assert result.commands[1].args[1] == 4294967295


@pytest.mark.parametrize(
    "segment",
    [
        b"AT*REF",  # no seq
        b"AT*REF=",
        b"AT*REF=x",
        b"AT*REF=-1,0",  # negative seq
        b"AT*REF=1,,0",  # empty middle argument
        b"AT*REF=1,0.5",  # floats travel as int32
        b"AT*REF=1,abc",
        b'AT*CONFIG=1,"unterminated',
        b'AT*CONFIG=1,"a"b',
        b"AT*REF=1,99999999999",  # beyond 32 bits
        b"AT*REF=1,4294967296",
        b"AT*REF=1,-2147483649",
        b"AT*REF=4294967296,0",
        b"at*ref=1,0",
        b"AT*ref=1,0",
        b"REF=1,0",
        b"AT*REF =1,0",
        b"AT*REF=1, 0",
        b"AT*REF=1,\xff",
        b"\xe9AT*REF=1,0",
        b"AT*REF=1,1_000",
        b"AT*REF=1,+5",
    ],
)
def test_malformed_commands_are_skipped_and_counted(segment: bytes) -> None:
    result = parse_at_datagram(b"AT*COMWDG=1\r" + segment + b"\rAT*COMWDG=2\r")
    assert result.malformed == 1
    assert [c.seq for c in result.commands] == [1, 2]


def test_datagram_limit() -> None:
    command = b'AT*CONFIG=1,"a:b","'
    exactly = command + b"x" * (MAX_DATAGRAM_BYTES - len(command) - 2) + b'"\r'
    assert len(exactly) == MAX_DATAGRAM_BYTES
    assert len(parse_at_datagram(exactly).commands) == 1
    with pytest.raises(AtParseError):
        parse_at_datagram(exactly + b"\r")


def test_arg_accessors_raise_declared_errors() -> None:
    command = AtCommand("CONFIG", 1, ("a:b", 5))
    with pytest.raises(AtParseError):
        command.int_arg(0)
    with pytest.raises(AtParseError):
        command.int_arg(2)
    with pytest.raises(AtParseError):
        command.float_arg(-1)


# --- property tests ---------------------------------------------------------------------------------------------

_fraction = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)
_flag = st.integers(min_value=0, max_value=7)
_PRINTABLE_NO_QUOTE = bytes(c for c in range(0x20, 0x7F) if c != ord('"'))
_ident = st.integers(min_value=0, max_value=2**32 - 1).map(lambda i: f"{i:08x}")
_key = st.sampled_from(["general:navdata_demo", "control:euler_angle_max", "video:video_channel", "custom:x_1"])

_TO_PRINTABLE = bytes(_PRINTABLE_NO_QUOTE[i % len(_PRINTABLE_NO_QUOTE)] for i in range(256))
_text = st.binary(max_size=40).map(lambda b: b.translate(_TO_PRINTABLE).decode("ascii"))  # config values

# Each operation: (encoder method name, args, the args the parser must return).
_Op = tuple[str, tuple[object, ...], str, tuple[str | int, ...]]


def _f(x: float) -> int:
    return float_to_int32(x)


_ops: st.SearchStrategy[_Op] = st.one_of(
    st.tuples(st.booleans(), st.booleans()).map(
        lambda a: ("ref", a, "REF", (REF_BASE | (512 if a[0] else 0) | (256 if a[1] else 0),))
    ),
    st.tuples(_flag, _fraction, _fraction, _fraction, _fraction).map(
        lambda a: ("pcmd", a, "PCMD", (a[0], *(_f(x) for x in a[1:])))
    ),
    st.just(("hover", (), "PCMD", (0, 0, 0, 0, 0))),
    st.tuples(_flag, _fraction, _fraction, _fraction, _fraction, _fraction, _fraction).map(
        lambda a: ("pcmd_mag", a, "PCMD_MAG", (a[0], *(_f(x) for x in a[1:])))
    ),
    st.just(("ftrim", (), "FTRIM", ())),
    st.integers(min_value=0, max_value=3).map(lambda d: ("calib", (d,), "CALIB", (d,))),
    st.tuples(_key, _text).map(lambda a: ("config", a, "CONFIG", a)),
    st.tuples(_ident, _ident, _ident).map(lambda a: ("config_ids", a, "CONFIG_IDS", a)),
    st.just(("comwdg", (), "COMWDG", ())),
    st.sampled_from([4, 5, 6]).map(lambda m: ("ctrl", (m,), "CTRL", (m, 0))),
)


@settings(max_examples=2000, deadline=None)
@given(_ops, st.integers(min_value=0, max_value=3))
def test_parse_of_encode_round_trips(op: _Op, earlier: int) -> None:
    method, args, name, expected_args = op
    enc = AtEncoder()
    prefix = [enc.comwdg() for _ in range(earlier)]  # the command under test is not always seq 1
    text = getattr(enc, method)(*args)
    (datagram,) = pack_datagrams([*prefix, text])
    result = parse_at_datagram(datagram)
    assert result.malformed == 0
    assert result.commands[-1] == AtCommand(name, earlier + 1, expected_args)
    if method in ("pcmd", "pcmd_mag"):
        floats = [result.commands[-1].float_arg(i) for i in range(1, len(expected_args))]
        assert floats == [struct.unpack("<f", struct.pack("<f", x))[0] for x in args[1:]]


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=1100))
def test_parser_fuzz_random_bytes(data: bytes) -> None:
    try:
        result = parse_at_datagram(data)
    except AtParseError:
        assert len(data) > MAX_DATAGRAM_BYTES
        return
    assert len(data) <= MAX_DATAGRAM_BYTES
    assert result.malformed >= 0
    assert all(isinstance(a, str | int) for c in result.commands for a in c.args)


_VALID = (
    b'AT*REF=1,290718208\rAT*PCMD_MAG=2,1,0,-1085485875,0,0,0,0\rAT*CONFIG=3,"general:navdata_demo","TRUE"\r'
    b"AT*CTRL=4,5,0\rAT*COMWDG=5\r"
)


@settings(max_examples=2000, deadline=None)
@given(st.binary(min_size=1, max_size=25))
def test_parser_fuzz_mutated_datagrams(blob: bytes) -> None:
    # blob[0] picks the cut; each following pair (index, value) overwrites one byte.
    data = bytearray(_VALID)
    pairs = [(blob[i], blob[i + 1]) for i in range(1, len(blob) - 1, 2)]
    for index, value in pairs:
        data[index % len(data)] = value
    cut = len(data) * blob[0] // 255
    result = parse_at_datagram(bytes(data[:cut]))
    assert len(result.commands) + result.malformed <= 5 + len(pairs)
