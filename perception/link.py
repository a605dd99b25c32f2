"""The UDP link between perception and the controller: ``SSOB`` and ``SSLG`` messages, receivers, watchdog.

Both messages are little-endian and fixed size, so that a Simulink UDP Receive block (or any C
struct) reads them; ``docs/link-protocol.md`` gives them byte by byte. The layout is the contract:
a change needs a new version number. ``SSOB`` is 48 bytes. ``SSLG`` is 52 bytes: the issue calls it
48 bytes with a CRC of the first 44, but its field list (20-byte header, seven f32, CRC) adds up to
52; every listed field and type is kept and the CRC covers the first 48 bytes (the docs say so).

``SSOB`` (perception to controller), struct ``<4sHHIQQffffI``::

    magic 'SSOB' | version u16 = 1 | flags u16 | sequence u32 | frame timestamp u64 (us, device clock)
    | send timestamp u64 (us, sender's monotonic clock) | z_m f32 | x_c f32 | z_m_raw f32 | x_c_raw f32
    | CRC-32 (zlib) u32 of bytes 0..43

``SSLG`` (controller to perception), struct ``<4sHHIQfffffffI``::

    magic 'SSLG' | version u16 = 1 | flags u16 | sequence u32 | timestamp u64 (us, controller clock)
    | thigh pitch f32 | thigh roll f32 | knee f32 | ankle f32 (rad) | grf f32 (N) | toe x f32 | toe z f32 (m)
    | CRC-32 u32 of bytes 0..47

Receivers never raise on what comes off the wire: every datagram is either accepted or rejected
with one cause (size, magic, version, crc, flags, range) and counted; sequence gaps, reordering,
duplicates and sender restarts are counted too. A watchdog (:meth:`Receiver.is_stale`) tells the
consumer when the last accepted message is older than a configurable age, so that a stale value is
never presented as fresh.
"""

from __future__ import annotations

import math
import socket
import struct
import time
import zlib
from dataclasses import dataclass, field

from .leg import LegState
from .obstacle import ObstacleEstimate

OBSTACLE_SIZE = 48
LEG_SIZE = 52
VERSION = 1
OBSTACLE_MAGIC = b"SSOB"
LEG_MAGIC = b"SSLG"

OBSTACLE_STRUCT = struct.Struct("<4sHHIQQffffI")
LEG_STRUCT = struct.Struct("<4sHHIQfffffffI")
assert OBSTACLE_STRUCT.size == OBSTACLE_SIZE and LEG_STRUCT.size == LEG_SIZE

#: SSOB flag bits.
FLAG_VALID = 1 << 0
FLAG_FALLBACK = 1 << 1
FLAG_NO_DATA = 1 << 2
FLAG_STALE = 1 << 3
OBSTACLE_FLAGS_MASK = FLAG_VALID | FLAG_FALLBACK | FLAG_NO_DATA | FLAG_STALE
#: SSLG flag bits.
FLAG_STANCE = 1 << 0
LEG_FLAGS_MASK = FLAG_STANCE

#: Accepted ranges (inclusive). Obstacle: heights and distances a prosthesis can act on; leg: the
#: ranges :class:`perception.leg.LegState` accepts, so an accepted message always converts.
OBSTACLE_RANGES = {
    "z_m": (-1.0, 2.0),
    "x_c": (-1.0, 5.0),
    "z_m_raw": (-1.0, 2.0),
    "x_c_raw": (-1.0, 5.0),
}
LEG_RANGES = {
    "thigh_pitch_rad": (-math.pi / 2, math.pi / 2),
    "thigh_roll_rad": (-math.pi / 2, math.pi / 2),
    "knee_rad": (-0.2, math.radians(120.0)),
    "ankle_rad": (-math.pi / 2, math.pi / 2),
    "grf_n": (-500.0, 10000.0),
    "toe_x_m": (-1000.0, 1000.0),
    "toe_z_m": (-2.0, 2.0),
}
#: f32 rounding tolerance for the range checks on the sender side.
_F32_SLACK = 1e-6

REJECT_CAUSES = ("size", "magic", "version", "crc", "flags", "range")


class LinkError(ValueError):
    """A message that cannot be packed or unpacked; ``cause`` is one of :data:`REJECT_CAUSES`."""

    def __init__(self, cause: str, message: str):
        super().__init__(message)
        self.cause = cause


def now_us() -> int:
    """Sender's monotonic clock in microseconds (``time.monotonic_ns`` // 1000)."""
    return time.monotonic_ns() // 1000


def seconds_to_us(t_s: float, name: str = "timestamp_s") -> int:
    """Seconds (float) to a u64 microsecond count; negative or non-finite values are errors."""
    if not (isinstance(t_s, (int, float)) and math.isfinite(t_s)) or t_s < 0 or t_s >= 1.8e13:
        raise LinkError("range", f"{name}: expected a finite time in [0, 1.8e13) s, got {t_s!r}")
    return int(round(t_s * 1e6))


# --------------------------------------------------------------------------------------- messages
@dataclass(frozen=True)
class ObstacleMessage:
    """One ``SSOB`` datagram's content (metres, microseconds).

    Examples
    --------
    >>> m = ObstacleMessage(flags=FLAG_VALID, sequence=7, frame_timestamp_us=1_000_000,
    ...                     send_timestamp_us=2_000_000, z_m=0.09, x_c=0.4, z_m_raw=0.08, x_c_raw=0.41)
    >>> raw = m.pack(); len(raw), raw[:4]
    (48, b'SSOB')
    >>> ObstacleMessage.unpack(raw).sequence, ObstacleMessage.unpack(raw).valid
    (7, True)
    """

    flags: int
    sequence: int
    frame_timestamp_us: int
    send_timestamp_us: int
    z_m: float
    x_c: float
    z_m_raw: float
    x_c_raw: float

    @property
    def valid(self) -> bool:
        return bool(self.flags & FLAG_VALID)

    @property
    def fallback(self) -> bool:
        return bool(self.flags & FLAG_FALLBACK)

    @property
    def no_data(self) -> bool:
        return bool(self.flags & FLAG_NO_DATA)

    @property
    def stale(self) -> bool:
        return bool(self.flags & FLAG_STALE)

    @classmethod
    def from_estimate(cls, estimate: ObstacleEstimate, sequence: int, *, stale: bool = False,
                      no_data: bool = False, send_timestamp_us: int | None = None) -> "ObstacleMessage":
        """The message for an :class:`~perception.obstacle.ObstacleEstimate`.

        ``no_data`` marks a message with no frame behind it (nothing captured yet); ``stale`` one
        whose frame is older than the sender's freshness limit. Either clears the valid bit, so a
        consumer that only reads bit 0 never acts on such a value.
        """
        flags = 0
        if estimate.valid and not (stale or no_data):
            flags |= FLAG_VALID
        if estimate.fallback:
            flags |= FLAG_FALLBACK
        if no_data:
            flags |= FLAG_NO_DATA
        if stale:
            flags |= FLAG_STALE
        return cls(flags=flags, sequence=int(sequence) & 0xFFFFFFFF,
                   frame_timestamp_us=seconds_to_us(estimate.timestamp_s, "estimate.timestamp_s"),
                   send_timestamp_us=now_us() if send_timestamp_us is None else int(send_timestamp_us),
                   z_m=float(estimate.z_m), x_c=float(estimate.x_c),
                   z_m_raw=float(estimate.z_m_raw), x_c_raw=float(estimate.x_c_raw))

    def check(self) -> None:
        """Raise :class:`LinkError` naming the field if anything is outside the contract."""
        _check_header(self.flags, OBSTACLE_FLAGS_MASK, self.sequence)
        for name in ("frame_timestamp_us", "send_timestamp_us"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 0 <= v < 2 ** 64:
                raise LinkError("range", f"SSOB.{name}: expected a u64 microsecond count, got {v!r}")
        if self.valid and self.no_data:
            raise LinkError("flags", "SSOB.flags: valid and no-data bits are both set")
        if self.valid and self.stale:
            raise LinkError("flags", "SSOB.flags: valid and stale bits are both set")
        _check_ranges("SSOB", self, OBSTACLE_RANGES)

    def pack(self) -> bytes:
        """48 bytes, CRC included; raises :class:`LinkError` for values outside the contract."""
        self.check()
        body = OBSTACLE_STRUCT.pack(OBSTACLE_MAGIC, VERSION, self.flags, self.sequence, self.frame_timestamp_us,
                                    self.send_timestamp_us, self.z_m, self.x_c, self.z_m_raw, self.x_c_raw, 0)
        return _with_crc(body)

    @classmethod
    def unpack(cls, data) -> "ObstacleMessage":
        """Parse and validate one datagram; raises :class:`LinkError` with a ``cause``."""
        fields = _unpack_checked(data, OBSTACLE_MAGIC, OBSTACLE_STRUCT, "SSOB")
        msg = cls(flags=fields[2], sequence=fields[3], frame_timestamp_us=fields[4], send_timestamp_us=fields[5],
                  z_m=fields[6], x_c=fields[7], z_m_raw=fields[8], x_c_raw=fields[9])
        msg.check()
        return msg

    def to_estimate(self, reason_if_invalid: str = "link_invalid") -> ObstacleEstimate:
        """Back to an :class:`ObstacleEstimate` (the receiver's view; key points etc. are not sent)."""
        valid = self.valid
        reason = "ok" if valid else ("no_data" if self.no_data else "stale_frame" if self.stale else reason_if_invalid)
        return ObstacleEstimate(z_m=self.z_m, x_c=self.x_c, z_m_raw=self.z_m_raw, x_c_raw=self.x_c_raw,
                                fallback=self.fallback, valid=valid, reason=reason,
                                timestamp_s=self.frame_timestamp_us * 1e-6)


@dataclass(frozen=True)
class LegMessage:
    """One ``SSLG`` datagram's content (radians, newtons, metres, microseconds).

    Examples
    --------
    >>> s = LegState(1.5, True, -0.2, 0.0, 0.3, 0.1, 600.0, 0.25, 0.0)
    >>> raw = LegMessage.from_state(s, sequence=3).pack()
    >>> back = LegMessage.unpack(raw).to_state()
    >>> back.stance, round(back.knee_rad, 6), back.timestamp_s
    (True, 0.3, 1.5)
    """

    flags: int
    sequence: int
    timestamp_us: int
    thigh_pitch_rad: float
    thigh_roll_rad: float
    knee_rad: float
    ankle_rad: float
    grf_n: float
    toe_x_m: float
    toe_z_m: float

    @property
    def stance(self) -> bool:
        return bool(self.flags & FLAG_STANCE)

    @classmethod
    def from_state(cls, state: LegState, sequence: int) -> "LegMessage":
        """The message for a :class:`~perception.leg.LegState` (``foot_y_m`` is not on the wire)."""
        return cls(flags=FLAG_STANCE if state.stance else 0, sequence=int(sequence) & 0xFFFFFFFF,
                   timestamp_us=seconds_to_us(state.timestamp_s, "LegState.timestamp_s"),
                   thigh_pitch_rad=float(state.thigh_pitch_rad), thigh_roll_rad=float(state.thigh_roll_rad),
                   knee_rad=float(state.knee_rad), ankle_rad=float(state.ankle_rad), grf_n=float(state.grf_n),
                   toe_x_m=float(state.toe_x_m), toe_z_m=float(state.toe_z_m))

    def check(self) -> None:
        _check_header(self.flags, LEG_FLAGS_MASK, self.sequence)
        if not isinstance(self.timestamp_us, int) or not 0 <= self.timestamp_us < 2 ** 64:
            raise LinkError("range", f"SSLG.timestamp_us: expected a u64 microsecond count, got {self.timestamp_us!r}")
        _check_ranges("SSLG", self, LEG_RANGES)

    def pack(self) -> bytes:
        self.check()
        body = LEG_STRUCT.pack(LEG_MAGIC, VERSION, self.flags, self.sequence, self.timestamp_us,
                               self.thigh_pitch_rad, self.thigh_roll_rad, self.knee_rad, self.ankle_rad,
                               self.grf_n, self.toe_x_m, self.toe_z_m, 0)
        return _with_crc(body)

    @classmethod
    def unpack(cls, data) -> "LegMessage":
        f = _unpack_checked(data, LEG_MAGIC, LEG_STRUCT, "SSLG")
        msg = cls(flags=f[2], sequence=f[3], timestamp_us=f[4], thigh_pitch_rad=f[5], thigh_roll_rad=f[6],
                  knee_rad=f[7], ankle_rad=f[8], grf_n=f[9], toe_x_m=f[10], toe_z_m=f[11])
        msg.check()
        return msg

    def to_state(self, foot_y_m: float = 0.0) -> LegState:
        # f32 can round a boundary value just past LegState's limits; clamp within the f32 slack.
        lo, hi = LEG_RANGES["knee_rad"]
        knee = min(max(self.knee_rad, lo), hi)
        return LegState(timestamp_s=self.timestamp_us * 1e-6, stance=self.stance,
                        thigh_pitch_rad=max(-math.pi / 2, min(math.pi / 2, self.thigh_pitch_rad)),
                        thigh_roll_rad=max(-math.pi / 2, min(math.pi / 2, self.thigh_roll_rad)),
                        knee_rad=knee, ankle_rad=self.ankle_rad, grf_n=self.grf_n,
                        toe_x_m=self.toe_x_m, toe_z_m=self.toe_z_m, foot_y_m=foot_y_m)


def _with_crc(body: bytes) -> bytes:
    n = len(body) - 4
    return body[:n] + struct.pack("<I", zlib.crc32(body[:n]))


def _check_header(flags, mask, sequence) -> None:
    if not isinstance(flags, int) or not 0 <= flags <= 0xFFFF:
        raise LinkError("flags", f"flags: expected a u16, got {flags!r}")
    if flags & ~mask:
        raise LinkError("flags", f"flags: reserved bits set (allowed mask 0x{mask:04x}), got 0x{flags:04x}")
    if not isinstance(sequence, int) or not 0 <= sequence <= 0xFFFFFFFF:
        raise LinkError("range", f"sequence: expected a u32, got {sequence!r}")


def _check_ranges(kind: str, msg, ranges: dict) -> None:
    for name, (lo, hi) in ranges.items():
        v = getattr(msg, name)
        # `not lo <= v <= hi` is also True for NaN.
        if not (isinstance(v, float) and lo - _F32_SLACK <= v <= hi + _F32_SLACK):
            raise LinkError("range", f"{kind}.{name}: expected {lo:g} to {hi:g}, got {v!r}")


def _unpack_checked(data, magic: bytes, st: struct.Struct, kind: str) -> tuple:
    n = len(data)
    if n != st.size:
        raise LinkError("size", f"{kind}: expected {st.size} bytes, got {n}")
    if data[:4] != magic:
        raise LinkError("magic", f"{kind}: expected magic {magic!r}, got {bytes(data[:4])!r}")
    fields = st.unpack(data)
    if fields[1] != VERSION:
        raise LinkError("version", f"{kind}: expected version {VERSION}, got {fields[1]}")
    crc = zlib.crc32(data[:n - 4])
    if crc != fields[-1]:
        raise LinkError("crc", f"{kind}: CRC-32 mismatch (computed 0x{crc:08x}, got 0x{fields[-1]:08x})")
    return fields


# --------------------------------------------------------------------------------------- receiver
@dataclass
class LinkCounters:
    """What a :class:`Receiver` has seen. ``rejected`` maps each cause to its count."""

    received: int = 0
    accepted: int = 0
    rejected: dict = field(default_factory=lambda: {c: 0 for c in REJECT_CAUSES})
    gaps: int = 0          # number of gap events (a forward jump by more than one)
    missing: int = 0       # sequence numbers skipped by those jumps (late arrivals subtract)
    reordered: int = 0     # accepted messages older than the newest one seen
    duplicates: int = 0    # a sequence number seen again (rejected as such, not delivered)
    restarts: int = 0      # a large backward jump: the sender restarted its sequence

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def to_dict(self) -> dict:
        return {"received": self.received, "accepted": self.accepted, "rejected": dict(self.rejected),
                "rejected_total": self.rejected_total, "gaps": self.gaps, "missing": self.missing,
                "reordered": self.reordered, "duplicates": self.duplicates, "restarts": self.restarts}


class Receiver:
    """Validates datagrams of one message kind, tracks sequence numbers and keeps a watchdog.

    Parameters
    ----------
    kind : {"obstacle", "leg"}
        Which message this receiver accepts (``SSOB`` or ``SSLG``).
    stale_after_s : float
        Watchdog: :meth:`is_stale` is True when no message was accepted within this time (receiver's
        monotonic clock), and before the first one.
    window : int
        How many recent sequence numbers are remembered to tell duplicates from late arrivals; a
        backward jump larger than this is taken as a sender restart.

    Examples
    --------
    >>> rx = Receiver("leg", stale_after_s=0.05)
    >>> s = LegState(0.0, True, -0.2, 0.0, 0.3, 0.1, 600.0, 0.0, 0.0)
    >>> rx.feed(LegMessage.from_state(s, 0).pack(), now_s=1.0).stance
    True
    >>> rx.feed(b"junk", now_s=1.0) is None, rx.counters.rejected["size"]
    (True, 1)
    >>> rx.is_stale(1.01), rx.is_stale(1.2)
    (False, True)
    """

    def __init__(self, kind: str, stale_after_s: float = 0.1, window: int = 1024):
        if kind not in ("obstacle", "leg"):
            raise ValueError(f"Receiver.kind: expected 'obstacle' or 'leg', got {kind!r}")
        if not (isinstance(stale_after_s, (int, float)) and math.isfinite(stale_after_s) and stale_after_s > 0):
            raise ValueError(f"Receiver.stale_after_s: expected a positive time in seconds, got {stale_after_s!r}")
        if not isinstance(window, int) or window < 1:
            raise ValueError(f"Receiver.window: expected a positive integer, got {window!r}")
        self.kind = kind
        self._cls = ObstacleMessage if kind == "obstacle" else LegMessage
        self.stale_after_s = float(stale_after_s)
        self.window = window
        self.counters = LinkCounters()
        self.latest = None              # the accepted message with the highest sequence number
        self.latest_received_s = None   # receiver clock when it (or any newer accepted one) came
        self.last_error = None
        self._highest = None
        self._recent = set()

    def feed(self, data, now_s: float | None = None):
        """Validate one datagram. Returns the message if accepted, else None (and counts why)."""
        c = self.counters
        c.received += 1
        try:
            msg = self._cls.unpack(data)
        except LinkError as e:
            c.rejected[e.cause] += 1
            self.last_error = str(e)
            return None
        except Exception as e:  # noqa: BLE001 - a receiver must survive anything off the wire
            c.rejected["size"] += 1
            self.last_error = f"unparseable datagram: {e}"
            return None
        seq = msg.sequence
        newest = True
        if self._highest is not None:
            d = (seq - self._highest) & 0xFFFFFFFF
            if d == 0:
                c.duplicates += 1
                return None
            if d < 2 ** 31:
                if d > 1:
                    c.gaps += 1
                    c.missing += d - 1
            elif (2 ** 32 - d) > self.window:
                c.restarts += 1
                self._recent.clear()
            elif seq in self._recent:
                c.duplicates += 1
                return None
            else:
                c.reordered += 1
                c.missing = max(0, c.missing - 1)
                newest = False
        self._recent.add(seq)
        if len(self._recent) > 2 * self.window:
            keep = {(seq - i) & 0xFFFFFFFF for i in range(self.window)}
            self._recent &= keep
        c.accepted += 1
        if newest:
            self._highest = seq
            self.latest = msg
            self.latest_received_s = time.monotonic() if now_s is None else float(now_s)
        return msg

    def age_s(self, now_s: float | None = None) -> float:
        """Seconds since the newest message was accepted (receiver clock); inf before the first."""
        if self.latest_received_s is None:
            return math.inf
        return (time.monotonic() if now_s is None else float(now_s)) - self.latest_received_s

    def is_stale(self, now_s: float | None = None) -> bool:
        """Watchdog: True when nothing was accepted within ``stale_after_s`` (or never)."""
        return self.age_s(now_s) > self.stale_after_s


# --------------------------------------------------------------------------------------- socket
def parse_host_port(text: str, name: str = "address") -> tuple:
    """``"HOST:PORT"`` to ``(host, port)``; errors name the parameter.

    Examples
    --------
    >>> parse_host_port("127.0.0.1:5005")
    ('127.0.0.1', 5005)
    """
    if not isinstance(text, str) or ":" not in text:
        raise ValueError(f"{name}: expected HOST:PORT, got {text!r}")
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"{name}: expected an integer port in HOST:PORT, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"{name}: expected a port 0 to 65535, got {p}")
    return host, p


class UdpEndpoint:
    """A non-blocking UDP socket bound to loopback by default, with a send peer.

    Parameters
    ----------
    bind : (host, port)
        Local address; port 0 picks a free one (see :attr:`address`). Loopback unless asked otherwise.
    peer : (host, port), optional
        Where :meth:`send` goes.
    rcvbuf_bytes : int
        Receive buffer asked of the kernel, so that bursts are not dropped before :meth:`drain`.
    """

    def __init__(self, bind=("127.0.0.1", 0), peer=None, rcvbuf_bytes: int = 1 << 20):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        except OSError:
            pass
        try:
            self.sock.bind(tuple(bind))
        except OSError as e:
            self.sock.close()
            raise ValueError(f"bind: cannot bind UDP {bind[0]}:{bind[1]} ({e.strerror})") from None
        self.sock.setblocking(False)
        self.peer = tuple(peer) if peer is not None else None
        self._buf = bytearray(65536)
        self.send_errors = 0

    @property
    def address(self) -> tuple:
        return self.sock.getsockname()

    def send(self, data: bytes, peer=None) -> bool:
        """Send one datagram; False (and counted) if the kernel refused it (no listener, full buffer)."""
        try:
            self.sock.sendto(data, peer or self.peer)
            return True
        except OSError:
            self.send_errors += 1
            return False

    def recv(self):
        """One datagram as bytes, or None if none is waiting."""
        try:
            n, _ = self.sock.recvfrom_into(self._buf)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            # e.g. ECONNREFUSED reported for an earlier send: nothing to read.
            return None
        return bytes(self._buf[:n])

    def drain(self, limit: int = 100000) -> list:
        """All datagrams waiting now (up to ``limit``)."""
        out = []
        while len(out) < limit:
            d = self.recv()
            if d is None:
                break
            out.append(d)
        return out

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is waiting or the timeout passes."""
        import select

        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        return bool(r)

    def close(self):
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def hexdump(data: bytes) -> str:
    """Offset-prefixed hex lines, 16 bytes a line (the format of ``docs/link-protocol.md``'s examples).

    Examples
    --------
    >>> print(hexdump(b"SSOB"))
    0000  53 53 4f 42
    """
    return "\n".join(f"{i:04x}  " + " ".join(f"{b:02x}" for b in data[i:i + 16]) for i in range(0, len(data), 16))


# --------------------------------------------------------------------------------------- fuzzing
def malformed_datagrams(kind: str, n: int, seed: int = 0) -> list:
    """``n`` datagrams that a ``kind`` receiver must reject, each for a known reason.

    A mix, in turn: random bytes of random length; random bytes of the exact size; a valid message
    truncated or extended; a valid message with one byte corrupted (CRC-32 detects every such
    error); the other message kind; a wrong version, reserved flag bits, or a NaN / infinite /
    out-of-range float, each with its CRC recomputed so that only the later checks can catch it.
    (Random bytes pass the magic, version and CRC checks with probability below 2^-60.)

    Examples
    --------
    >>> rx = Receiver("leg")
    >>> all(rx.feed(d, now_s=0.0) is None for d in malformed_datagrams("leg", 400, seed=1))
    True
    >>> rx.counters.rejected_total, min(rx.counters.rejected.values()) > 0
    (400, True)
    """
    import random

    if kind not in ("obstacle", "leg"):
        raise ValueError(f"kind: expected 'obstacle' or 'leg', got {kind!r}")
    rng = random.Random(seed)
    ob = ObstacleMessage(FLAG_VALID, 42, 1_234_567_890, 9_876_543_210, 0.09, 0.35, 0.08, 0.35).pack()
    lg = LegMessage(FLAG_STANCE, 7, 1_500_000, -0.2, 0.0, 0.3, 0.1, 600.0, 0.25, 0.0).pack()
    good, other = (ob, lg) if kind == "obstacle" else (lg, ob)
    size = len(good)
    first_float = 28 if kind == "obstacle" else 20
    n_flag_bits = 4 if kind == "obstacle" else 1
    out = []
    for i in range(n):
        r = i % 8
        if r == 0:
            d = rng.randbytes(rng.randrange(0, 200))
        elif r == 1:
            d = rng.randbytes(size)
        elif r == 2:
            d = good[:rng.randrange(0, size)] if rng.random() < 0.5 else good + rng.randbytes(rng.randrange(1, 64))
        elif r == 3:
            j = rng.randrange(size)
            d = good[:j] + bytes([good[j] ^ rng.randrange(1, 256)]) + good[j + 1:]
        elif r == 4:
            d = other
        elif r == 5:
            d = _with_crc(good[:4] + struct.pack("<H", rng.choice([0, 2, 3, 0xFFFF])) + good[6:])
        elif r == 6:
            d = _with_crc(good[:6] + struct.pack("<H", 1 << rng.randrange(n_flag_bits, 16)) + good[8:])
        else:
            j = first_float + 4 * rng.randrange((size - 4 - first_float) // 4)
            v = rng.choice([float("nan"), float("inf"), -float("inf"), 1e6, -1e6])
            d = _with_crc(good[:j] + struct.pack("<f", v) + good[j + 4:])
        out.append(d)
    return out
