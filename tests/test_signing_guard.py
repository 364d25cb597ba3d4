"""Both ends' signing guards (sim/wire/signing.py, offboard/link/signing.py) in one process, against stock pymavlink
codecs signing the way mavutil's `setup_signing` does (an independent peer): what is accepted, what is dropped
and how it is counted, and that a forged frame never moves a stream's timestamp (pymavlink's own check stores
it before it looks at the signature)."""

from __future__ import annotations

import hashlib

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.link.signing import SigningGuard as AgentGuard
from offboard.link.signing import signing_timestamp
from sim.wire.signing import SigningGuard as VehicleGuard

KEY = hashlib.sha256(b"guard test").digest()
OTHER = hashlib.sha256(b"not the key").digest()
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def _peer(key: bytes, link_id: int = 5, ahead_s: float = 0.0) -> mavlink.MAVLink:
    """A stock pymavlink codec (255/190) signing with `key`, its timestamp at the wall clock (+ ahead_s)."""
    mav = mavlink.MAVLink(None, 255, 190)
    mav.signing.secret_key, mav.signing.link_id, mav.signing.sign_outgoing = key, link_id, True
    mav.signing.timestamp = signing_timestamp() + int(ahead_s * 100_000)
    return mav


def _unsigned() -> mavlink.MAVLink:
    return mavlink.MAVLink(None, 255, 190)


def _receiver(guard, link_id: int = 0) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, 1, 1)
    mav.robust_parsing = True
    guard.attach(mav, link_id)
    return mav


def _arm(peer) -> bytes:
    return peer.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(peer)


def _got(rx, frame: bytes) -> bool:
    """True if the receiver decoded the frame as a message (not refused as BAD_DATA)."""
    return [m.get_type() for m in rx.parse_buffer(frame) or []] == ["COMMAND_LONG"]


def _counts(guard) -> tuple[int, int, int, int]:
    """(accepted, unsigned refused, bad signature, stale/replayed) of either guard."""
    if isinstance(guard, AgentGuard):
        return guard.accepted, guard.dropped_unsigned, guard.dropped_bad_signature, guard.dropped_replay
    return guard.accepted, guard.rejected_unsigned, guard.rejected_bad_signature, guard.rejected_replay


GUARDS = [pytest.param(lambda: AgentGuard(KEY, require_signing=True), id="agent"),
          pytest.param(lambda: VehicleGuard(KEY), id="vehicle")]


@pytest.mark.parametrize("make", GUARDS)
def test_good_frame_accepted_replay_and_reordered_frames_refused_as_old(make):
    g = make()
    rx, peer = _receiver(g), _peer(KEY)
    first, second = _arm(peer), _arm(peer)
    assert _got(rx, second)
    assert not _got(rx, second)  # the same frame again
    assert not _got(rx, first)   # an older frame of the same stream, behind a newer one
    assert _counts(g) == (1, 0, 0, 2)


@pytest.mark.parametrize("make", GUARDS)
def test_forged_future_frame_is_a_bad_signature_and_does_not_lock_out_the_real_stream(make):
    g = make()
    rx, real = _receiver(g), _peer(KEY)
    assert _got(rx, _arm(real))
    forger = _peer(OTHER, ahead_s=10 * 86400)  # the same stream (link 5, 255/190), ten days ahead
    for _ in range(3):
        assert not _got(rx, _arm(forger))
    assert _got(rx, _arm(real)), "the real sender's next frame must still be accepted"
    fresh = _peer(OTHER, link_id=9, ahead_s=3600)  # a new stream, forged: not recorded either
    assert not _got(rx, _arm(fresh))
    assert _got(rx, _arm(_peer(KEY, link_id=9)))
    assert _counts(g) == (3, 0, 4, 0)


@pytest.mark.parametrize("make", GUARDS)
def test_forged_stale_frame_counts_as_a_bad_signature_not_as_old(make):
    g = make()
    rx, real = _receiver(g), _peer(KEY)
    assert _got(rx, _arm(real))
    assert not _got(rx, _arm(_peer(OTHER, ahead_s=-5)))       # behind the stream's last timestamp
    assert not _got(rx, _arm(_peer(OTHER, link_id=7, ahead_s=-600)))  # a new stream 10 min behind
    assert not _got(rx, _arm(_peer(KEY, link_id=8, ahead_s=-600)))    # the key, but 10 min behind: old
    assert _counts(g) == (1, 0, 2, 1)


def test_vehicle_lets_only_heartbeat_and_radio_status_come_unsigned():
    g = VehicleGuard(KEY)
    rx, peer = _receiver(g), _unsigned()
    got = [m.get_type() for f in (peer.heartbeat_encode(6, 8, 0, 0, 4).pack(peer),
                                  peer.radio_status_encode(200, 190, 80, 30, 20, 0, 0).pack(peer), _arm(peer))
           for m in rx.parse_buffer(f)]
    assert got == ["HEARTBEAT", "RADIO_STATUS", "BAD_DATA"]
    assert (g.unsigned_allowed, g.rejected) == (2, 1)
    assert g.report_due(100.0) == "Signing: 1 rejected (unsig 1 bad 0 old 0)"
    assert g.report_due(100.5) is None  # at most one a second, and only when the count moved
    assert not _got(rx, _arm(peer))
    assert g.report_due(101.0) == "Signing: 2 rejected (unsig 2 bad 0 old 0)" and g.report_due(103.0) is None
    assert "signing rejected 2 (unsigned 2, bad signature 0, replayed 0); accepted 0 signed, 2 unsigned" in g.summary()


def test_vehicle_shares_its_stream_table_a_frame_replayed_on_another_link_is_old():
    g = VehicleGuard(KEY)
    offboard_link, gcs_link = _receiver(g, 0), _receiver(g, 1)
    frame = _arm(_peer(KEY))
    assert _got(offboard_link, frame) and not _got(gcs_link, frame)
    assert (g.accepted, g.rejected_replay) == (1, 1)


@pytest.mark.parametrize("require", [False, True])
def test_agent_accepts_unsigned_frames_unless_signing_is_required_then_only_radio_status(require):
    g = AgentGuard(KEY, require_signing=require)
    rx, peer = _receiver(g), _unsigned()
    assert _got(rx, _arm(peer)) is not require
    assert [m.get_type() for m in rx.parse_buffer(peer.radio_status_encode(1, 2, 3, 4, 5, 0, 0).pack(peer))] == [
        "RADIO_STATUS"]
    assert (g.unsigned_accepted, g.dropped_unsigned) == ((1, 1) if require else (2, 0))
    assert g.last_drop == ("unsigned" if require else "")


@pytest.mark.parametrize("make", GUARDS)
def test_what_a_guard_sends_is_signed_on_the_wall_clock_and_stock_pymavlink_verifies_it(make):
    g = make()
    tx = _receiver(g, link_id=3)
    tx.signing.timestamp = signing_timestamp() - 3600 * 100_000  # an hour behind (few frames sent since)
    frame = tx.heartbeat_encode(2, 12, 0, 0, 4).pack(tx)
    ts = int.from_bytes(frame[-12:-6], "little")
    assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED and frame[-13] == 3
    assert abs(ts - signing_timestamp()) < 100_000, "the outgoing timestamp follows the wall clock"
    assert int.from_bytes(tx.heartbeat_encode(2, 12, 0, 0, 4).pack(tx)[-12:-6], "little") > ts  # +1 at least
    peer = mavlink.MAVLink(None, 255, 190)
    peer.signing.secret_key, peer.signing.timestamp = KEY, signing_timestamp()
    peer.signing.allow_unsigned_callback = lambda mav, msg_id: False
    assert [m.get_type() for m in peer.parse_buffer(frame)] == ["HEARTBEAT"] and peer.signing.goodsig_count == 1
