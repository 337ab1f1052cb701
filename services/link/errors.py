"""One exception hierarchy for the AR.Drone 2 wire codecs (AT, navdata, PaVE, video decoding).

Every parser in `services.link` raises only these for bad input; anything else escaping a parser is a bug
(the corrupted-capture and property tests check exactly that).
"""

from __future__ import annotations


class LinkProtocolError(Exception):
    """Base class: bytes from or for the drone that do not follow the AR.Drone 2 protocol."""


class AtEncodeError(LinkProtocolError, ValueError):
    """An AT command could not be encoded (bad argument, datagram over 1024 bytes)."""


class AtParseError(LinkProtocolError):
    """An AT datagram cannot be parsed at all (over 1024 bytes: the drone rejects it whole)."""


class NavdataError(LinkProtocolError):
    """A navdata packet is malformed: too short, wrong magic, bad checksum, option past the end."""


class NavdataMagicError(NavdataError):
    """The header magic is not 0x55667788."""


class NavdataChecksumError(NavdataError):
    """The checksum option does not match the byte sum of the packet."""


class NavdataTruncatedError(NavdataError):
    """The packet ends before its header or an option's declared size."""


class PaveError(LinkProtocolError):
    """A PaVE record is malformed (bad signature, header size, payload size)."""


class VideoDecodeError(LinkProtocolError):
    """An H.264 access unit could not be decoded."""
