"""CRTP framing shared by the simulated firmware services.

A CRTP header byte is ``port << 4 | 0b11 << 2 | channel``; the two middle bits
are ignored on receipt and always set on transmission, as the firmware does.
Payloads carry at most 30 bytes.  Error numbers are the newlib ``errno`` values
the firmware answers with (identical to Linux for the codes used here).
"""

from __future__ import annotations

Packet = tuple[int, bytes]
"""One CRTP packet: (header byte, payload of at most 30 bytes)."""

MAX_DATA = 30

PORT_CONSOLE = 0x0
PORT_PARAM = 0x2
PORT_COMMANDER = 0x3
PORT_MEM = 0x4
PORT_LOG = 0x5
PORT_LOCALIZATION = 0x6
PORT_SETPOINT_GENERIC = 0x7
PORT_SETPOINT_HL = 0x8
PORT_SUPERVISOR = 0x9
PORT_PLATFORM = 0xD
PORT_LINK = 0xF

NULL_HEADER = 0xFF
"""Port 15 channel 3: the null packet (radio poll, UDP scan probe)."""

PROTOCOL_VERSION = 12

# errno values (newlib, as returned by the firmware)
EIO = 5
E2BIG = 7
ENOEXEC = 8
ENOENT = 2
ENOMEM = 12
EACCES = 13
EBUSY = 16
EEXIST = 17
EINVAL = 22


def header(port: int, channel: int) -> int:
    """Header byte for ``port`` (0-15) and ``channel`` (0-3)."""
    return ((port & 0x0F) << 4) | 0x0C | (channel & 0x03)


def split_header(value: int) -> tuple[int, int]:
    """(port, channel) of a header byte."""
    return (value >> 4) & 0x0F, value & 0x03


def packet(port: int, channel: int, data: bytes | bytearray) -> Packet:
    """A reply packet, payload truncated to the CRTP maximum."""
    return header(port, channel), bytes(data[:MAX_DATA])
