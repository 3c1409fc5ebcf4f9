"""Length-prefixed frames: ``uint32 big-endian length N | N bytes``. No I/O.

The decoder is fed whatever bytes arrived and hands back complete frame bodies;
it keeps partial frames between calls, so it works the same for a socket, a
pipe or a test feeding one byte at a time.

Example::

    dec = FrameDecoder(max_frame=1 << 20)
    wire = encode_frame(b"hello") + encode_frame(b"world")[:3]
    dec.feed(wire)          # [b"hello"]; the partial second frame is kept
    dec.buffered            # 3
"""

from __future__ import annotations

import struct

from bbd.errors import BbdError, ErrorKind

#: PROTOCOL.md "Framing": the default `max_frame` (1 MiB)
DEFAULT_MAX_FRAME = 1 << 20
HEADER = struct.Struct(">I")
HEADER_SIZE = HEADER.size
#: the largest length a uint32 header can announce
MAX_ENCODABLE = 0xFFFFFFFF


class FrameTooLarge(BbdError):
    """A peer announced a frame longer than `max_frame`.

    The stream cannot be resynchronised without reading the oversized body, so
    the receiver answers once and closes (PROTOCOL.md "Framing").
    """

    def __init__(self, size: int, limit: int) -> None:
        self.size = size
        self.limit = limit
        #: frames completed in the same `feed` before the oversized header
        self.frames: list[bytes] = []
        super().__init__(
            ErrorKind.FRAME_TOO_LARGE,
            f"frame of {size} bytes exceeds the limit of {limit} bytes",
            size=size,
            limit=limit,
        )


def encode_frame(body: bytes | bytearray | memoryview) -> bytes:
    """Prefix `body` with its length.

    Example::

        encode_frame(b"\\x80")   # b"\\x00\\x00\\x00\\x01\\x80"
    """
    n = len(body)
    if n > MAX_ENCODABLE:
        raise ValueError(f"frame of {n} bytes cannot be length-prefixed with a uint32")
    return HEADER.pack(n) + bytes(body)


class FrameDecoder:
    """Incremental decoder of length-prefixed frames.

    `feed` returns the complete frames in order. A header announcing more than
    `max_frame` raises `FrameTooLarge` (carrying, in `frames`, the frames that
    came before it in the same data); after that the decoder is poisoned
    (every later `feed` raises again), because the stream is out of sync.

    Example::

        dec = FrameDecoder(max_frame=16)
        dec.feed(b"\\x00\\x00\\x00\\x02hi\\x00")   # [b"hi"]; one header byte kept
        dec.feed(b"\\x00\\x00\\x02ok")             # [b"ok"]
    """

    __slots__ = ("_buf", "_error", "_need", "max_frame")

    def __init__(self, max_frame: int = DEFAULT_MAX_FRAME) -> None:
        self.max_frame = max_frame
        self._buf = bytearray()
        # body length of the frame being read, or -1 while reading a header
        self._need = -1
        self._error: FrameTooLarge | None = None

    @property
    def buffered(self) -> int:
        """Bytes held of an incomplete frame (its header excluded once parsed)."""
        return len(self._buf)

    @property
    def in_frame(self) -> bool:
        """True when a frame has started but not finished (a peer that goes away
        now went away mid-frame)."""
        return bool(self._buf) or self._need >= 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Add received bytes; return every frame body completed by them."""
        if self._error is not None:
            raise self._error
        buf = self._buf
        buf += data
        out: list[bytes] = []
        pos = 0
        end = len(buf)
        while True:
            if self._need < 0:
                if end - pos < HEADER_SIZE:
                    break
                (n,) = HEADER.unpack_from(buf, pos)
                if n > self.max_frame:
                    err = FrameTooLarge(n, self.max_frame)
                    err.frames = out
                    self._error = FrameTooLarge(n, self.max_frame)
                    del buf[:]
                    raise err
                pos += HEADER_SIZE
                self._need = n
            if end - pos < self._need:
                break
            out.append(bytes(buf[pos : pos + self._need]))
            pos += self._need
            self._need = -1
        if pos:
            del buf[:pos]
        return out
