"""Cost of MAVLink 2 signing per frame, in one process: the vehicle's pack (fast unsigned framing vs pymavlink's
signed pack) and the receive side (parse unsigned vs parse + verify), for LOCAL_POSITION_NED.

    python benchmarks/bench_signing.py [--n 20000]
Prints medians and p99 over 20 batches and the signed/unsigned ratios (same process, same run).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.wire.mavlink_io import MAVLink, pack_v2  # noqa: E402
from sim.wire.signing import SigningGuard  # noqa: E402


def _batches(fn, n: int, k: int = 20) -> list[float]:
    out = []
    for _ in range(k):
        t = time.perf_counter()
        for _ in range(n // k):
            fn()
        out.append((time.perf_counter() - t) / (n // k) * 1e6)
    return sorted(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20000)
    n = ap.parse_args().n
    key = hashlib.sha256(b"bench").digest()
    plain, signed = MAVLink(None, 1, 1), MAVLink(None, 1, 1)
    SigningGuard(key).attach(signed, 0)
    msg = plain.local_position_ned_encode(1234, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)

    def pack(mav):
        def f():
            pack_v2(msg, mav)
            mav.seq = (mav.seq + 1) % 256
        return f

    rx_plain, rx_signed = MAVLink(None, 255, 190), MAVLink(None, 255, 190)
    guard = SigningGuard(key)
    guard.attach(rx_signed, 0)
    frame_plain = pack_v2(msg, plain)
    frames = [pack_v2(msg, signed) for _ in range(n)]  # fresh timestamps: each verifies once
    it = iter(frames)

    rows = [("pack unsigned (fast)", _batches(pack(plain), n)), ("pack signed", _batches(pack(signed), n)),
            ("parse unsigned", _batches(lambda: rx_plain.parse_buffer(frame_plain), n)),
            ("parse + verify signed", _batches(lambda: rx_signed.parse_buffer(next(it)), n))]
    assert guard.accepted == n // 20 * 20 and guard.rejected == 0, guard.summary()  # every frame verified
    for name, b in rows:
        print(f"{name:24s} median {statistics.median(b):6.2f} us  p99 {b[-1]:6.2f} us per frame")
    print(f"ratio pack signed/unsigned {statistics.median(rows[1][1]) / statistics.median(rows[0][1]):.2f}; "
          f"parse signed/unsigned {statistics.median(rows[3][1]) / statistics.median(rows[2][1]):.2f}")


if __name__ == "__main__":
    main()
