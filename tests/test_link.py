"""The UDP link: byte layout, validation, receivers' counters and watchdog, fuzzing over real loopback UDP."""

import math
import random
import re
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception import link
from perception.leg import LegState
from perception.link import (FLAG_FALLBACK, FLAG_NO_DATA, FLAG_STALE, FLAG_STANCE, FLAG_VALID, LEG_SIZE,
                             OBSTACLE_SIZE, LegMessage, LinkError, ObstacleMessage, Receiver, UdpEndpoint)
from perception.obstacle import ObstacleEstimate

DOC = Path(__file__).resolve().parents[1] / "docs" / "link-protocol.md"


def _obstacle(seq=42, flags=FLAG_VALID, **kw):
    d = dict(flags=flags, sequence=seq, frame_timestamp_us=1_234_567_890, send_timestamp_us=9_876_543_210,
             z_m=0.09, x_c=0.35, z_m_raw=0.08, x_c_raw=0.35)
    d.update(kw)
    return ObstacleMessage(**d)


def _leg(seq=7, flags=FLAG_STANCE, **kw):
    d = dict(flags=flags, sequence=seq, timestamp_us=1_500_000, thigh_pitch_rad=-0.2, thigh_roll_rad=0.0,
             knee_rad=0.3, ankle_rad=0.1, grf_n=600.0, toe_x_m=0.25, toe_z_m=0.0)
    d.update(kw)
    return LegMessage(**d)


def _with_crc(body: bytes) -> bytes:
    return body[:-4] + struct.pack("<I", zlib.crc32(body[:-4]))


# ------------------------------------------------------------------------------- layout
def test_sizes_and_field_offsets():
    raw = _obstacle().pack()
    assert len(raw) == OBSTACLE_SIZE == 48
    assert raw[0:4] == b"SSOB"
    assert struct.unpack_from("<H", raw, 4)[0] == 1
    assert struct.unpack_from("<H", raw, 6)[0] == FLAG_VALID
    assert struct.unpack_from("<I", raw, 8)[0] == 42
    assert struct.unpack_from("<Q", raw, 12)[0] == 1_234_567_890
    assert struct.unpack_from("<Q", raw, 20)[0] == 9_876_543_210
    assert struct.unpack_from("<4f", raw, 28) == pytest.approx((0.09, 0.35, 0.08, 0.35), abs=1e-7)
    assert struct.unpack_from("<I", raw, 44)[0] == zlib.crc32(raw[:44])

    raw = _leg().pack()
    assert len(raw) == LEG_SIZE == 52
    assert raw[0:4] == b"SSLG"
    assert struct.unpack_from("<Q", raw, 12)[0] == 1_500_000
    assert struct.unpack_from("<7f", raw, 20) == pytest.approx((-0.2, 0.0, 0.3, 0.1, 600.0, 0.25, 0.0), abs=1e-6)
    assert struct.unpack_from("<I", raw, 48)[0] == zlib.crc32(raw[:48])


def _doc_hex_blocks():
    text = DOC.read_text()
    blocks = re.findall(r"```text\n(.*?)```", text, flags=re.S)
    out = []
    for b in blocks:
        data = bytes.fromhex("".join(line[6:] for line in b.strip().splitlines()))
        out.append((b.strip(), data))
    return out


def test_documented_hex_examples_match_the_code():
    blocks = _doc_hex_blocks()
    assert len(blocks) == 2
    (ob_text, ob_bytes), (lg_text, lg_bytes) = blocks
    assert link.hexdump(_obstacle().pack()) == ob_text
    assert link.hexdump(_leg().pack()) == lg_text
    assert ObstacleMessage.unpack(ob_bytes).sequence == 42
    assert LegMessage.unpack(lg_bytes).stance


def test_documented_crc_values_match():
    text = DOC.read_text()
    assert f"CRC 0x{zlib.crc32(_obstacle().pack()[:44]):08x}" in text
    assert f"CRC 0x{zlib.crc32(_leg().pack()[:48]):08x}" in text


# ------------------------------------------------------------------------------- round trips
def test_round_trip_from_estimate_and_state():
    est = ObstacleEstimate(z_m=0.09, x_c=0.41, z_m_raw=0.08, x_c_raw=0.40, fallback=False, valid=True,
                           reason="ok", timestamp_s=12.345678)
    m = ObstacleMessage.from_estimate(est, sequence=5)
    back = ObstacleMessage.unpack(m.pack())
    assert back.valid and not back.fallback and not back.stale and not back.no_data
    assert back.frame_timestamp_us == 12_345_678
    e2 = back.to_estimate()
    assert e2.valid and e2.reason == "ok"
    assert e2.z_m == pytest.approx(0.09, abs=1e-7) and e2.x_c == pytest.approx(0.41, abs=1e-7)

    s = LegState(3.25, False, 0.31, -0.02, 1.1, -0.2, 0.0, 1.5, 0.04)
    back = LegMessage.unpack(LegMessage.from_state(s, 99).pack()).to_state()
    assert not back.stance and back.timestamp_s == pytest.approx(3.25)
    assert back.knee_rad == pytest.approx(1.1, abs=1e-6) and back.toe_x_m == pytest.approx(1.5, abs=1e-6)


def test_stale_and_no_data_clear_the_valid_bit():
    est = ObstacleEstimate(z_m=0.09, x_c=0.41, z_m_raw=0.08, x_c_raw=0.40, fallback=False, valid=True, reason="ok")
    m = ObstacleMessage.unpack(ObstacleMessage.from_estimate(est, 1, stale=True).pack())
    assert m.stale and not m.valid and m.to_estimate().reason == "stale_frame"
    nd = ObstacleEstimate.invalid("no_frame")
    m = ObstacleMessage.unpack(ObstacleMessage.from_estimate(nd, 2, no_data=True).pack())
    assert m.no_data and m.fallback and not m.valid and m.to_estimate().reason == "no_data"


def test_pack_refuses_values_outside_the_contract():
    with pytest.raises(LinkError, match="SSOB.z_m: expected -1 to 2"):
        _obstacle(z_m=float("nan")).pack()
    with pytest.raises(LinkError, match="reserved bits"):
        _obstacle(flags=0x10).pack()
    with pytest.raises(LinkError, match="valid and no-data"):
        _obstacle(flags=FLAG_VALID | FLAG_NO_DATA).pack()
    with pytest.raises(LinkError, match="SSLG.grf_n"):
        _leg(grf_n=1e9).pack()
    with pytest.raises(LinkError, match="sequence: expected a u32"):
        _leg(seq=2 ** 32).pack()
    with pytest.raises(LinkError, match="timestamp_s: expected a finite time"):
        LegMessage.from_state(LegState(-1.0, True, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 0)


finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


@settings(max_examples=200, deadline=None)
@given(flags=st.sampled_from([0, FLAG_VALID, FLAG_VALID | FLAG_FALLBACK, FLAG_NO_DATA | FLAG_FALLBACK, FLAG_STALE]),
       seq=st.integers(0, 2 ** 32 - 1), t1=st.integers(0, 2 ** 64 - 1), t2=st.integers(0, 2 ** 64 - 1),
       z=st.floats(-1, 2, width=32), x=st.floats(-1, 5, width=32))
def test_obstacle_round_trip_property(flags, seq, t1, t2, z, x):
    m = ObstacleMessage(flags, seq, t1, t2, z, x, z, x)
    assert ObstacleMessage.unpack(m.pack()) == m


@settings(max_examples=200, deadline=None)
@given(stance=st.booleans(), seq=st.integers(0, 2 ** 32 - 1), t=st.integers(0, 2 ** 64 - 1),
       pitch=st.floats(-1.5, 1.5, width=32), roll=st.floats(-1.5, 1.5, width=32), knee=st.floats(-0.125, 2.0, width=32), grf=st.floats(-500, 1e4, width=32),
       toe_x=st.floats(-1000, 1000, width=32), toe_z=st.floats(-2, 2, width=32))
def test_leg_round_trip_property(stance, seq, t, pitch, roll, knee, grf, toe_x, toe_z):
    m = LegMessage(int(stance), seq, t, pitch, roll, knee, -roll, grf, toe_x, toe_z)
    assert LegMessage.unpack(m.pack()) == m


@settings(max_examples=500, deadline=None)
@given(data=st.binary(min_size=0, max_size=120))
def test_arbitrary_bytes_never_raise_anything_but_link_error(data):
    for cls in (ObstacleMessage, LegMessage):
        try:
            cls.unpack(data)
        except LinkError as e:
            assert e.cause in link.REJECT_CAUSES


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=24, max_size=24))
def test_correct_crc_with_arbitrary_payload_is_accepted_or_rejected_by_range(payload):
    # Header right and CRC right: only the flags/range checks stand between the bytes and the controller.
    body = b"SSOB" + struct.pack("<HH", 1, 0) + payload[:4] + b"\0" * 16 + payload[4:20] + b"\0" * 4
    raw = _with_crc(body)
    rx = Receiver("obstacle")
    msg = rx.feed(raw, now_s=0.0)
    if msg is None:
        assert rx.counters.rejected["range"] == 1
    else:
        assert all(math.isfinite(v) for v in (msg.z_m, msg.x_c, msg.z_m_raw, msg.x_c_raw))


# ------------------------------------------------------------------------------- each rejection cause
def _bad_obstacles():
    good = _obstacle().pack()
    return {
        "size": [good[:47], good + b"\0", b"", b"SSOB"],
        "magic": [b"SSOX" + good[4:], b"SSLG" + good[4:]],
        "version": [_with_crc(good[:4] + struct.pack("<H", 2) + good[6:])],
        "crc": [good[:44] + b"\0\0\0\0", good[:30] + bytes([good[30] ^ 1]) + good[31:]],
        "flags": [_with_crc(good[:6] + struct.pack("<H", 0x0100) + good[8:]),
                  _with_crc(good[:6] + struct.pack("<H", FLAG_VALID | FLAG_STALE) + good[8:])],
        "range": [_with_crc(good[:28] + struct.pack("<f", v) + good[32:])
                  for v in (float("nan"), float("inf"), -float("inf"), 2.5, -3.0)],
    }


def _bad_legs():
    good = _leg().pack()
    return {
        "size": [good[:48], good + b"x"],
        "magic": [b"SSOB" + good[4:]],
        "version": [_with_crc(good[:4] + struct.pack("<H", 0) + good[6:])],
        "crc": [good[:48] + b"\1\2\3\4"],
        "flags": [_with_crc(good[:6] + struct.pack("<H", 2) + good[8:])],
        "range": [_with_crc(good[:28] + struct.pack("<f", 2.5) + good[32:]),     # knee 143 deg
                  _with_crc(good[:20] + struct.pack("<f", float("nan")) + good[24:]),
                  _with_crc(good[:36] + struct.pack("<f", float("inf")) + good[40:])],
    }


@pytest.mark.parametrize("kind,bad", [("obstacle", _bad_obstacles()), ("leg", _bad_legs())])
def test_every_rejection_cause_is_counted(kind, bad):
    rx = Receiver(kind)
    for cause, datagrams in bad.items():
        before = rx.counters.rejected[cause]
        for d in datagrams:
            assert rx.feed(d, now_s=0.0) is None
        assert rx.counters.rejected[cause] - before == len(datagrams), (cause, rx.last_error)
    n = sum(len(v) for v in bad.values())
    assert rx.counters.received == n and rx.counters.rejected_total == n and rx.counters.accepted == 0
    assert rx.latest is None and rx.is_stale(0.0)


def test_unpack_error_messages_name_what_is_wrong():
    with pytest.raises(LinkError, match="SSOB: expected 48 bytes, got 47"):
        ObstacleMessage.unpack(_obstacle().pack()[:47])
    with pytest.raises(LinkError, match="SSLG: expected magic b'SSLG', got b'SSOB'"):
        LegMessage.unpack(b"SSOB" + _leg().pack()[4:])
    with pytest.raises(LinkError, match="expected version 1, got 2"):
        ObstacleMessage.unpack(_bad_obstacles()["version"][0])
    with pytest.raises(LinkError, match="CRC-32 mismatch"):
        ObstacleMessage.unpack(_bad_obstacles()["crc"][0])


def test_receiver_survives_non_bytes():
    rx = Receiver("obstacle")
    for junk in (None, 5, "SSOB" * 12, object()):
        assert rx.feed(junk, now_s=0.0) is None
    assert rx.counters.rejected_total == 4


# ------------------------------------------------------------------------------- sequence tracking, watchdog
def test_gaps_reordering_duplicates_restarts():
    rx = Receiver("obstacle")
    feed = lambda s: rx.feed(_obstacle(seq=s).pack(), now_s=0.0)
    for s in (0, 1, 2):
        assert feed(s) is not None
    assert feed(5) is not None                      # gap: 3, 4 missing
    assert rx.counters.gaps == 1 and rx.counters.missing == 2
    late = feed(3)                                  # late arrival: delivered, not the newest
    assert late is not None and late.sequence == 3 and rx.latest.sequence == 5
    assert rx.counters.reordered == 1 and rx.counters.missing == 1
    assert feed(3) is None and feed(5) is None      # duplicates
    assert rx.counters.duplicates == 2
    assert feed(6) is not None and rx.counters.gaps == 1
    assert feed(0) is None                          # an old number seen before: duplicate
    feed(100_000)                                   # a big jump forward is a gap
    assert rx.counters.gaps == 2
    assert feed(1) is not None                      # far backward: the sender restarted
    assert rx.counters.restarts == 1 and rx.latest.sequence == 1
    c = rx.counters
    assert c.accepted == 8 and c.rejected_total == 0 and c.received == 11 and c.duplicates == 3


def test_sequence_wraps_at_2_32():
    rx = Receiver("leg")
    for s in (2 ** 32 - 2, 2 ** 32 - 1, 0, 1):
        assert rx.feed(_leg(seq=s).pack(), now_s=0.0) is not None
    assert rx.counters.gaps == 0 and rx.counters.reordered == 0 and rx.latest.sequence == 1


def test_watchdog_marks_stale_after_the_configured_time():
    rx = Receiver("obstacle", stale_after_s=0.02)
    assert rx.is_stale(0.0) and rx.age_s(0.0) == math.inf
    rx.feed(_obstacle(seq=0).pack(), now_s=10.0)
    assert not rx.is_stale(10.019) and rx.is_stale(10.021)
    assert rx.age_s(10.5) == pytest.approx(0.5)
    rx.feed(b"garbage", now_s=10.5)                 # rejected traffic does not feed the watchdog
    assert rx.is_stale(10.5)
    rx.feed(_obstacle(seq=1).pack(), now_s=10.6)
    assert not rx.is_stale(10.61)
    with pytest.raises(ValueError, match="stale_after_s: expected a positive time"):
        Receiver("obstacle", stale_after_s=0)
    with pytest.raises(ValueError, match="kind: expected 'obstacle' or 'leg'"):
        Receiver("imu")


def test_parse_host_port():
    assert link.parse_host_port("localhost:7") == ("localhost", 7)
    with pytest.raises(ValueError, match="--to: expected HOST:PORT"):
        link.parse_host_port("5005", "--to")
    with pytest.raises(ValueError, match="port 0 to 65535"):
        link.parse_host_port("h:70000")


# ------------------------------------------------------------------------------- fuzz over real loopback UDP
def _fuzz_over_udp(kind: str, n_bad: int, valid_every: int, seed: int):
    bad = link.malformed_datagrams(kind, n_bad, seed)
    make = (lambda s: _obstacle(seq=s).pack()) if kind == "obstacle" else (lambda s: _leg(seq=s).pack())
    rx_sock = UdpEndpoint(("127.0.0.1", 0), rcvbuf_bytes=4 << 20)
    tx = UdpEndpoint(("127.0.0.1", 0), peer=rx_sock.address)
    rx = Receiver(kind, stale_after_s=1.0)
    delivered = []
    seq = 0
    sent = 0
    batch = 64
    try:
        for start in range(0, len(bad), batch):
            for d in bad[start:start + batch]:
                tx.send(d)
                sent += 1
                if sent % valid_every == 0:
                    tx.send(make(seq))
                    seq += 1
                    sent += 1
            expected = sent
            deadline = time.monotonic() + 5.0
            while rx.counters.received < expected and time.monotonic() < deadline:
                if rx_sock.wait(0.5):
                    for d in rx_sock.drain():
                        m = rx.feed(d)
                        if m is not None:
                            delivered.append(m.sequence)
    finally:
        tx.close()
        rx_sock.close()
    return rx, delivered, seq, sent


@pytest.mark.parametrize("kind", ["obstacle", "leg"])
def test_100k_malformed_datagrams_over_loopback_are_all_rejected_and_valid_traffic_survives(kind):
    n_bad = 100_000
    rx, delivered, n_valid, sent = _fuzz_over_udp(kind, n_bad, valid_every=100, seed=1 if kind == "obstacle" else 2)
    c = rx.counters
    assert c.received == sent == n_bad + n_valid, "loopback dropped datagrams"
    assert c.rejected_total == n_bad, c.to_dict()
    assert c.accepted == n_valid and delivered == list(range(n_valid))
    assert c.gaps == 0 and c.reordered == 0 and c.duplicates == 0
    for cause in ("size", "magic", "version", "crc", "flags", "range"):
        assert c.rejected[cause] > 0, (cause, c.to_dict())
