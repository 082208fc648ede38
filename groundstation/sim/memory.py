"""Memory port (4) of the simulated firmware.

Two memories, in the order the firmware registers them: the memory tester
(id 0, type 0x15, 4 KiB of virtual bytes ``address & 0xFF``, writes accepted)
and the high-level commander's trajectory memory (id 1, type 0x12, 4096 bytes,
kept per drone).  Channel 0 enumerates them (count; per id: type, uint32 size,
8 serial bytes), channel 1 reads ``(id, uint32 address, length)`` answering
``(id, address, status, data)``, channel 2 writes ``(id, address, data)``
answering ``(id, address, status)``.  A transfer past the end of the trajectory
memory, or longer than a packet holds, fails with status ``EIO`` and changes no
byte.  Unknown memory ids (which make the firmware assert) also answer ``EIO``.
"""

from __future__ import annotations

import struct

from groundstation.sim import crtp

INFO_CH, READ_CH, WRITE_CH = 0, 1, 2
CMD_GET_NBR, CMD_GET_INFO = 1, 2
TYPE_MEMORY_TESTER = 0x15
TYPE_TRAJECTORY = 0x12
TESTER_ID, TRAJECTORY_ID = 0, 1
TESTER_SIZE = 0x1000
TRAJECTORY_SIZE = 4096
MAX_READ = crtp.MAX_DATA - 6
SERIAL_BYTES = 8


class MemoryService:
    """Memory requests for every drone; trajectory bytes per drone in ``trajectory``."""

    def __init__(self, count: int):
        self.trajectory = [bytearray(TRAJECTORY_SIZE) for _ in range(count)]
        self._types = [(TYPE_MEMORY_TESTER, TESTER_SIZE), (TYPE_TRAJECTORY, TRAJECTORY_SIZE)]

    def handle(self, index: int, channel: int, data: bytes) -> list[crtp.Packet]:
        """Replies of drone ``index`` to one packet on ``channel``."""
        if not data:
            return []
        if channel == INFO_CH:
            return self._info(data)
        if channel == READ_CH and len(data) >= 6:
            return self._read(index, data)
        if channel == WRITE_CH and len(data) >= 5:
            return self._write(index, data)
        return []

    def _info(self, data: bytes) -> list[crtp.Packet]:
        if data[0] == CMD_GET_NBR:
            return [crtp.packet(crtp.PORT_MEM, INFO_CH, bytes([CMD_GET_NBR, len(self._types)]))]
        if data[0] == CMD_GET_INFO and len(data) >= 2 and data[1] < len(self._types):
            mem_type, size = self._types[data[1]]
            body = struct.pack("<BBBI", CMD_GET_INFO, data[1], mem_type, size)
            return [crtp.packet(crtp.PORT_MEM, INFO_CH, body + bytes(SERIAL_BYTES))]
        return []

    def _read(self, index: int, data: bytes) -> list[crtp.Packet]:
        mem_id, address, length = struct.unpack_from("<BIB", data)
        content = self.read(index, mem_id, address, length)
        status = bytes([crtp.EIO]) if content is None else b"\0" + content
        return [crtp.packet(crtp.PORT_MEM, READ_CH, data[:5] + status)]

    def _write(self, index: int, data: bytes) -> list[crtp.Packet]:
        mem_id, address = struct.unpack_from("<BI", data)
        ok = self.write(index, mem_id, address, data[5:])
        return [crtp.packet(crtp.PORT_MEM, WRITE_CH, data[:5] + bytes([0 if ok else crtp.EIO]))]

    def read(self, index: int, mem_id: int, address: int, length: int) -> bytes | None:
        """Bytes of a memory of drone ``index``, None when the read fails."""
        if length > MAX_READ:
            return None
        if mem_id == TESTER_ID:
            return bytes((address + i) & 0xFF for i in range(length))
        if mem_id == TRAJECTORY_ID and address + length <= TRAJECTORY_SIZE:
            return bytes(self.trajectory[index][address : address + length])
        return None

    def write(self, index: int, mem_id: int, address: int, payload: bytes) -> bool:
        """Store bytes in a memory of drone ``index``: True on success."""
        if mem_id == TESTER_ID:
            return True
        if mem_id == TRAJECTORY_ID and address + len(payload) <= TRAJECTORY_SIZE:
            self.trajectory[index][address : address + len(payload)] = payload
            return True
        return False
