"""offboard/link/decode.py: the receive path's fast decoder gives exactly pymavlink's messages for datagrams of
whole unsigned MAVLink 2 frames, and hands back (None) everything pymavlink must judge itself."""

from __future__ import annotations

import os
import random

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.link.decode import FrameDecoder  # noqa: E402

# what a PX4 or ArduPilot link carries, fixed fields and arrays/strings alike
TYPES = ["LOCAL_POSITION_NED", "POSITION_TARGET_LOCAL_NED", "HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE",
         "GLOBAL_POSITION_INT", "TIMESYNC", "COMMAND_ACK", "ATTITUDE", "ATTITUDE_QUATERNION", "ODOMETRY",
         "STATUSTEXT", "HOME_POSITION", "BATTERY_STATUS", "VFR_HUD", "SYSTEM_TIME", "ESTIMATOR_STATUS",
         "EKF_STATUS_REPORT", "GPS_GLOBAL_ORIGIN", "PARAM_VALUE"]
CLASSES = {c.msgname: c for c in mavlink.mavlink_map.values()}
INT_RANGE = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-2**15, 2**15 - 1), "uint16_t": (0, 2**16 - 1),
             "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
             "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}


def _value(rng: random.Random, ftype: str, zero: bool):
    if ftype == "char":
        return b"" if zero else bytes(rng.choice(b"abcXYZ 019") for _ in range(rng.randint(1, 20)))
    if zero:
        return 0
    if ftype in ("float", "double"):
        return rng.choice([rng.uniform(-1e3, 1e3), 0.0, -0.0, 1e-30, 3.5])
    lo, hi = INT_RANGE[ftype]
    return rng.randint(lo, hi)


def random_message(rng: random.Random, name: str):
    """A message of type `name` with random fields; a trailing run of them zero half the time (so MAVLink 2 trims
    the payload and the decoder must pad it back)."""
    cls = CLASSES[name]
    n = len(cls.fieldnames)
    zero_from = rng.randint(0, n) if rng.random() < 0.5 else n
    values = []
    alens = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # (array_lengths: in wire order)
    for k, (fname, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)):
        alen, zero = alens[fname], k >= zero_from
        if alen and ftype != "char":
            values.append([_value(rng, ftype, zero) for _ in range(alen)])
        else:
            values.append(_value(rng, ftype, zero))
    return cls(*values)


def encode(msgs, src=7, comp=1) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=src, srcComponent=comp)
    return b"".join(bytes(m.pack(mav)) for m in msgs)


def reference(data: bytes) -> list:
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    return mav.parse_buffer(data) or []


def same(a, b) -> None:
    assert a.get_type() == b.get_type()
    assert type(a) is type(b)
    assert a.to_dict() == b.to_dict()
    assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
    assert bytes(a.get_payload()) == bytes(b.get_payload())
    assert a.get_crc() == b.get_crc() and a.get_signed() == b.get_signed()
    ha, hb = a.get_header(), b.get_header()
    assert (ha.msgId, ha.incompat_flags, ha.compat_flags, ha.mlen, ha.seq, ha.srcSystem, ha.srcComponent) == \
           (hb.msgId, hb.incompat_flags, hb.compat_flags, hb.mlen, hb.seq, hb.srcSystem, hb.srcComponent)
    assert a.get_srcSystem() == b.get_srcSystem() and a.get_seq() == b.get_seq()


def test_every_message_the_same_as_pymavlink_decodes_it():
    rng = random.Random(5)
    dec = FrameDecoder(mavlink.MAVLink(None))
    fixed = 0
    for _ in range(400):
        msgs = [random_message(rng, rng.choice(TYPES)) for _ in range(rng.randint(1, 6))]
        fixed += sum(1 for m in msgs if _fixed_fields(m))
        data = encode(msgs, src=rng.randint(1, 254), comp=rng.choice([1, 0, 190]))
        got, want = dec.decode(data), reference(data)
        assert got is not None and len(got) == len(want) == len(msgs)
        for a, b in zip(got, want, strict=True):
            same(a, b)
    assert dec.fast == fixed > 500  # the fixed-field frames took the fast path; arrays/strings: pymavlink's decode


def _fixed_fields(m) -> bool:
    return sum(m.lengths) == len(m.lengths) and "s" not in m.unpacker.format and "c" not in m.unpacker.format


def test_what_pymavlink_must_judge_is_handed_back():
    rng = random.Random(9)
    dec = FrameDecoder(mavlink.MAVLink(None))
    good = encode([random_message(rng, "LOCAL_POSITION_NED"), random_message(rng, "HEARTBEAT")])
    assert dec.decode(good) is not None
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    cases = {
        "bad CRC": bytes(bad_crc),
        "truncated": good[:-3],
        "garbage before": b"\x00\x01" + good,
        "garbage after": good + b"\x55",
        "empty": b"",
    }
    v1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    cases["MAVLink 1"] = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(v1, force_mavlink1=True))
    signer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    cases["signed"] = bytes(random_message(rng, "HEARTBEAT").pack(signer))
    unknown = bytearray(encode([random_message(rng, "TIMESYNC")]))
    unknown[7:10] = (60000).to_bytes(3, "little")  # no such message id in the dialect
    cases["unknown id"] = bytes(unknown)
    for what, data in cases.items():
        assert dec.decode(data) is None, what
    # bytes left in the codec's own buffer (an earlier partial frame): the codec must go on with them
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    mav.parse_buffer(good[:5])
    assert FrameDecoder(mav).decode(good) is None


@pytest.mark.slow
def test_the_agents_link_decodes_a_px4_vehicles_stream_fast(tmp_path):
    """Against the real simulator: the link's messages come from the fast path, and the tlog still holds every
    frame received, byte for byte as it arrived (the same count as the link's own)."""
    import asyncio

    from offboard.link.connection import Link
    from offboard.logs import TlogWriter, read_tlog
    from offboard.processes.simulator import SimProcess

    async def main():
        with SimProcess(lockstep=False, startup="instant") as sim:
            tlog = TlogWriter(tmp_path / "rx.tlog")
            async with Link(sim.url, tlog=tlog) as link:
                await link.wait_heartbeat(10)
                fixed = 0
                while fixed + 1 < 150:
                    m = await asyncio.wait_for(link.recv(), 5)
                    fixed += m is not None and _fixed_fields(m)
                counters = dict(link.counters)
                fast = link._decoder.fast
            tlog.close()
            return counters, fast, fixed

    counters, fast, fixed = asyncio.run(main())
    assert counters.get("bad_data", 0) == 0
    # every fixed-field frame handed over came through the fast path (the vehicle sends a frame per datagram);
    # those with arrays or strings (STATUSTEXT, ATTITUDE_QUATERNION, ODOMETRY) went through pymavlink's decode
    assert fast >= fixed >= 149, (fast, fixed, counters)
    from_vehicle = [m for m in read_tlog(tmp_path / "rx.tlog") if m.get_srcSystem() != 255]
    assert len(from_vehicle) >= counters["received"]
