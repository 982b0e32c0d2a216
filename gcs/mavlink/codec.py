"""pymavlink wrapped at the edge: cheap frame encoding, the one frame splitter, decoding.

Encoding: pymavlink builds a message object and repacks its header for every send
(~130k messages/s per core).  A simulator of hundreds of vehicles streams tens of
thousands of messages per second, so :class:`FrameEncoder` packs MAVLink 2 frames
directly from each message class's wire layout (taken from pymavlink's generated
dialect, so the wire format has one source of truth), with the fastcrc CRC pymavlink
itself uses.  The frame is packed once and sent to every destination.

Receiving: :func:`split_frames` is the one place a datagram becomes frames, for the
simulator's vehicles and the daemon's monitor alike: framing, CRC and the counters, by
the rules of MAVLink's reference parsers (its docstring).  :class:`MessageCodec.decode`
then lets pymavlink unpack the payload -- except for the one message that arrives per
vehicle at the control rate (SET_POSITION_TARGET_LOCAL_NED, unsigned MAVLink 2), which it
unpacks itself with the same wire layout into the same pymavlink message class
(pymavlink's generic decode was a third of the simulator's per-setpoint cost).
Signatures are verified separately (:mod:`columba.gcs.mavlink.signing`), never by
pymavlink.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import common as mavlink

from columba.gcs.mavlink.signing import MAVLINK_IFLAG_SIGNED, SIGNATURE_LEN, Signer

try:  # the CRC implementation pymavlink uses when available
    from fastcrc import crc16 as _crc16

    _mcrf4xx: Callable[[bytes, int], int] = _crc16.mcrf4xx
except ImportError:  # pragma: no cover - fastcrc is a declared dependency

    def _mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
        for b in data:
            tmp = b ^ (crc & 0xFF)
            tmp = (tmp ^ (tmp << 4)) & 0xFF
            crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
        return crc & 0xFFFF


MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_V2 = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid
MAVError = mavlink.MAVError
Message = mavlink.MAVLink_message

# the CRC_EXTRA byte of every message the dialect defines (the last byte of each CRC)
CRC_EXTRA: dict[int, bytes] = {msgid: bytes((cls.crc_extra,)) for msgid, cls in mavlink.mavlink_map.items()}


def frame_crc(buf: bytes, start: int, end: int, crc_extra: bytes) -> int:
    """The CRC of a frame whose header (without the magic byte) and payload are
    ``buf[start:end]``: CRC-16/MCRF4XX over them, then the message's CRC_EXTRA byte."""
    return _mcrf4xx(crc_extra, _mcrf4xx(buf[start:end], 0xFFFF))


@dataclass
class LinkCounters:
    """What arrived on a vehicle's socket, and what went out.  All monotonic counts."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_frames: int = 0  # frames accepted (CRC-valid, and whatever the receiver checks on top)
    rx_garbage_bytes: int = 0  # bytes skipped while looking for a frame start
    rx_truncated: int = 0  # frames cut short by the end of the datagram
    rx_bad_crc: int = 0  # frames dropped whole: bad CRC, unknown incompat flags, a payload pymavlink refuses
    rx_unknown_msgid: int = 0  # message ids the dialect does not define (their CRC cannot be checked)
    rx_mavlink1: int = 0  # CRC-valid MAVLink 1 frames among those split
    rx_unsigned_rejected: int = 0
    rx_bad_signature: int = 0
    rx_replay: int = 0
    rx_wrong_target: int = 0
    rx_ignored: int = 0  # valid messages the simulator has no use for
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    commands: int = 0
    tx_messages: int = 0
    tx_datagrams: int = 0
    tx_bytes: int = 0
    tx_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def add(self, other: LinkCounters) -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


class MessageSpec:
    """Wire layout of one message type, from pymavlink's generated class."""

    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.msgid: int = cls.id
        self.crc_extra: int = cls.crc_extra
        self.crc_extra_byte = bytes((cls.crc_extra,))
        self.name: str = cls.msgname
        self._struct = cls.unpacker
        # constructor order -> wire order; arrays (not strings) are flattened
        order = [cls.fieldnames.index(name) for name in cls.ordered_fieldnames]
        self._order = order
        self._flatten = [
            length > 0 and cls.fieldtypes[idx] != "char"
            for idx, length in zip(order, cls.array_lengths)
        ]
        self._has_arrays = any(self._flatten)
        self._strings = [cls.fieldtypes[idx] == "char" for idx in order]

    def payload(self, values: Sequence[Any]) -> bytes:
        """Pack field values given in pymavlink constructor order."""
        if not self._has_arrays and not any(self._strings):
            return self._struct.pack(*[values[i] for i in self._order])
        flat: list[Any] = []
        for i, flatten, is_str in zip(self._order, self._flatten, self._strings):
            v = values[i]
            if flatten:
                flat.extend(v)
            elif is_str:
                flat.append(v.encode() if isinstance(v, str) else bytes(v))
            else:
                flat.append(v)
        return self._struct.pack(*flat)


# Decoded without pymavlink's generic path: flat messages (no arrays, no strings) only.
FAST_DECODED: tuple[str, ...] = ("SET_POSITION_TARGET_LOCAL_NED",)


class _FastLayout:
    """What decoding one flat message type needs, taken from pymavlink's class."""

    def __init__(self, cls: type) -> None:
        if any(length != 1 for length in cls.lengths) or "char" in cls.fieldtypes:
            raise ValueError(f"{cls.msgname}: not a flat message")
        self.cls = cls
        self.unpacker = cls.unpacker
        self.size: int = cls.unpacker.size
        self.orders: tuple[int, ...] = tuple(cls.orders)
        self.crc_extra = bytes((cls.crc_extra,))


class MessageCodec:
    """Message specs by name (cached per codec) and pymavlink decoding."""

    def __init__(self) -> None:
        self._specs: dict[str, MessageSpec] = {}
        self._decoder = mavlink.MAVLink(None)
        self._decoder.robust_parsing = True
        self._fast: dict[int, _FastLayout] = {}
        for name in FAST_DECODED:
            cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
            self._fast[cls.id] = _FastLayout(cls)

    def spec(self, name: str) -> MessageSpec:
        spec = self._specs.get(name)
        if spec is None:
            cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
            spec = self._specs[name] = MessageSpec(cls)
        return spec

    def spec_by_id(self, msgid: int) -> MessageSpec | None:
        cls = mavlink.mavlink_map.get(msgid)
        return None if cls is None else self.spec(cls.msgname)

    def decode(self, frame: bytes) -> Message:
        """Decode one complete frame; raises MAVError on a bad CRC or payload."""
        if len(frame) >= 12 and frame[0] == MAGIC_V2 and frame[2] == 0:
            fast = self._fast.get(frame[7] | frame[8] << 8 | frame[9] << 16)
            if fast is not None and frame[1] == len(frame) - 12 and frame[1] <= fast.size:
                return self._decode_flat(frame, fast)
        return self._decoder.decode(bytearray(frame))

    @staticmethod
    def _decode_flat(frame: bytes, fast: _FastLayout) -> Message:
        """pymavlink's decode for an unsigned MAVLink 2 frame of a flat message (the
        caller checked the marker, flags and length): CRC over header and payload plus
        the type's CRC_EXTRA, the truncated payload zero-extended, fields reordered
        from wire order to constructor order."""
        crc = frame[-2] | frame[-1] << 8
        expected = frame_crc(frame, 1, len(frame) - 2, fast.crc_extra)
        if crc != expected:
            raise MAVError(f"invalid MAVLink CRC in msgID {fast.cls.id} 0x{crc:04x} should be 0x{expected:04x}")
        values = fast.unpacker.unpack(bytes(frame[10:-2]).ljust(fast.size, b"\x00"))
        msg = fast.cls(*[values[i] for i in fast.orders])
        msg._signed = False
        msg._msgbuf = bytearray(frame)
        msg._payload = msg._msgbuf[6:-2]
        msg._crc = crc
        msg._header = mavlink.MAVLink_header(fast.cls.id, 0, frame[3], frame[1], frame[4], frame[5], frame[6])
        return msg


class FrameEncoder:
    """MAVLink 2 frames from one system/component, with its own sequence number."""

    def __init__(self, sysid: int, compid: int = 1, signer: Signer | None = None) -> None:
        self.sysid = sysid
        self.compid = compid
        self.signer = signer
        self.seq = 0

    def encode(self, spec: MessageSpec, values: Sequence[Any], now_unix_s: float = 0.0) -> bytes:
        payload = spec.payload(values)
        # MAVLink 2 truncates trailing zero bytes of the payload (at least one byte stays)
        payload = payload.rstrip(b"\x00") or b"\x00"
        flags = MAVLINK_IFLAG_SIGNED if self.signer is not None else 0
        msgid = spec.msgid
        header = HEADER_V2.pack(
            MAGIC_V2, len(payload), flags, 0, self.seq, self.sysid, self.compid, msgid & 0xFFFF, msgid >> 16
        )
        self.seq = (self.seq + 1) & 0xFF
        body = header + payload
        frame = body + struct.pack("<H", frame_crc(body, 1, len(body), spec.crc_extra_byte))
        if self.signer is not None:
            frame += self.signer.sign(frame, now_unix_s)
        return frame


class RawFrame(NamedTuple):
    """One frame cut from a datagram, header fields parsed, content not yet checked.

    A named tuple, not a frozen dataclass: one is made for every frame received, and a
    frozen dataclass costs several times as much to build.
    """

    data: bytes
    version: int
    signed: bool
    msgid: int
    sysid: int
    compid: int


def split_frames(datagram: bytes, counters: LinkCounters) -> Iterator[RawFrame]:
    """The CRC-valid frames of one datagram, in order; everything else counted, never raised.

    The rules of MAVLink's reference parsers (PX4's C library, pymavlink):

    * bytes before a start marker (0xFD MAVLink 2, 0xFE MAVLink 1) are garbage, skipped;
    * the length byte is trusted: a frame is header, payload, CRC, and the 13-byte
      signature when the MAVLink 2 "signed" flag is set; a frame that fails a check is
      dropped whole and the scan goes on after it;
    * a MAVLink 2 frame with incompatibility flags other than "signed" is discarded (the
      spec); one whose id the dialect does not define cannot be checked (its CRC_EXTRA
      is unknown) and is only counted;
    * a frame running past the end of the datagram is truncated and ends the scan (a
      frame never spans datagrams).

    Signatures are not checked here (:class:`~columba.gcs.mavlink.signing.SignatureVerifier`
    has the key).
    """
    i, n = 0, len(datagram)
    while i < n:
        magic = datagram[i]
        if magic == MAGIC_V2:
            if i + 3 > n:
                counters.rx_truncated += 1
                return
            flags = datagram[i + 2]
            signed = flags & MAVLINK_IFLAG_SIGNED
            crc_at = i + 10 + datagram[i + 1]
            end = crc_at + 2 + (SIGNATURE_LEN if signed else 0)
            if end > n:
                counters.rx_truncated += 1
                return
            msgid = datagram[i + 7] | datagram[i + 8] << 8 | datagram[i + 9] << 16
            version, ids_at = 2, i + 5
        elif magic == MAGIC_V1:
            if i + 2 > n:
                counters.rx_truncated += 1
                return
            flags = signed = 0
            crc_at = i + 6 + datagram[i + 1]
            end = crc_at + 2
            if end > n:
                counters.rx_truncated += 1
                return
            msgid = datagram[i + 5]
            version, ids_at = 1, i + 3
        else:
            j = i + 1
            while j < n and datagram[j] != MAGIC_V2 and datagram[j] != MAGIC_V1:
                j += 1
            counters.rx_garbage_bytes += j - i
            i = j
            continue
        extra = CRC_EXTRA.get(msgid)
        if flags & ~MAVLINK_IFLAG_SIGNED:
            counters.rx_bad_crc += 1
        elif extra is None:
            counters.rx_unknown_msgid += 1
        elif frame_crc(datagram, i + 1, crc_at, extra) != datagram[crc_at] | datagram[crc_at + 1] << 8:
            counters.rx_bad_crc += 1
        else:
            if version == 1:
                counters.rx_mavlink1 += 1
            yield RawFrame(datagram[i:end], version, bool(signed), msgid, datagram[ids_at], datagram[ids_at + 1])
        i = end
