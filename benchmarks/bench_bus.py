"""A 10 Hz control loop on the servo bus, against the emulator in its own process.

Each tick reads both servos (one sync read of present current .. present
temperature, 21 bytes each) and writes both goal positions (one sync write),
first on the bare `ServoBus`, then through `RealHand.observe()` +
`RealHand.apply()` (the same two bus operations plus the safety checks).
The emulator paces its replies by the bytes' time on the wire at the chosen
baud; the USB adapter's latency timer is not emulated (on a U2D2/USB2Dynamixel
set it to 1 ms: the default 16 ms can add up to 16 ms per reply).

Prints per baud: the busy time of a tick (mean, p95, max), the achieved period
(mean, max) and the headroom 1 - p95 busy / 100 ms, against the target
(>= 50 % headroom) and the wire time alone.

    python benchmarks/bench_bus.py                   # 57,600 and 1,000,000 baud, 100 ticks each
    python benchmarks/bench_bus.py --ticks 30 --bauds 57600
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from handplan.hardware.bus import ServoBus
from handplan.hardware.calibration import load_calibration
from handplan.hardware.real_hand import TICK_BLOCK, open_real_hand

PERIOD = 0.1
TARGET_HEADROOM = 0.5
READ_BYTES = 21  # present_current (126) .. present_temperature (146)


def wire_ms(baud: int) -> float:
    """Bytes of one tick on the wire: sync read instruction + 2 status packets + sync write, 10 bits each."""
    sync_read = 14 + 2
    replies = 2 * (11 + READ_BYTES)
    sync_write = 14 + 2 * (1 + 4)
    return (sync_read + replies + sync_write) * 10 / baud * 1000


def start_emulator(baud: int) -> tuple[subprocess.Popen, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "handplan.cli", "hand", "emulate", "--baud", str(baud),
                             "--sim", "cyl35"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=env)
    return proc, proc.stdout.readline().strip()


def run_loop(tick, ticks: int, warmup: int = 3) -> dict:
    for _ in range(warmup):  # the emulator's first answers come while it is still warming up
        tick()
    busy, periods = [], []
    next_tick = time.monotonic()
    last = None
    for _ in range(ticks):
        t0 = time.monotonic()
        if last is not None:
            periods.append(t0 - last)
        last = t0
        tick()
        busy.append(time.monotonic() - t0)
        next_tick += PERIOD
        time.sleep(max(0.0, next_tick - time.monotonic()))
    b, p = np.array(busy) * 1000, np.array(periods) * 1000
    return {"busy_mean_ms": b.mean(), "busy_p95_ms": np.percentile(b, 95), "busy_max_ms": b.max(),
            "period_mean_ms": p.mean(), "period_max_ms": p.max(),
            "headroom": 1.0 - np.percentile(b, 95) / (PERIOD * 1000)}


def bench_baud(baud: int, ticks: int) -> dict:
    cal = load_calibration()
    proc, port = start_emulator(baud)
    try:
        with ServoBus(port, baud) as bus:
            for i in cal.ids:
                bus.write(i, "torque_enable", 1)
            goals = {a.id: a.to_ticks(cal.open_angle) for a in cal.actuators}

            def bus_tick():
                bus.sync_read(cal.ids, *TICK_BLOCK)
                bus.sync_write("goal_position", goals)

            raw = run_loop(bus_tick, ticks)
            raw["retries"] = bus.stats["retries"]
            bus.torque_off(cal.ids)
        with open_real_hand(port, baud, cal) as hand:
            hand.reset()

            def hand_tick():
                hand.observe()
                hand.apply((0.0, 0.0))

            real = run_loop(hand_tick, ticks)
            real["retries"] = hand.bus.stats["retries"]
            stopped = hand.stop_reason
    finally:
        proc.terminate()
        proc.wait(timeout=5)
    return {"baud": baud, "wire_ms": wire_ms(baud), "bus": raw, "real_hand": real, "stop_reason": stopped}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=100)
    ap.add_argument("--bauds", default="57600,1000000")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    results = [bench_baud(int(b), args.ticks) for b in args.bauds.split(",")]
    if args.json:
        print(json.dumps(results, default=float))
        return
    print(f"10 Hz loop, both servos read + written per tick, {args.ticks} ticks; target headroom "
          f">= {TARGET_HEADROOM:.0%} (p95 busy <= {PERIOD * 1000 * (1 - TARGET_HEADROOM):.0f} ms)")
    print(f"{'baud':>9} {'loop':>10} {'wire ms':>8} {'busy mean':>10} {'p95':>7} {'max':>7} "
          f"{'period mean':>12} {'max':>7} {'headroom':>9} {'retries':>8}")
    for r in results:
        for name in ("bus", "real_hand"):
            m = r[name]
            ok = "ok" if m["headroom"] >= TARGET_HEADROOM else "MISSED"
            print(f"{r['baud']:>9} {name:>10} {r['wire_ms']:8.1f} {m['busy_mean_ms']:10.1f} {m['busy_p95_ms']:7.1f} "
                  f"{m['busy_max_ms']:7.1f} {m['period_mean_ms']:12.1f} {m['period_max_ms']:7.1f} "
                  f"{m['headroom']:8.0%} {m['retries']:8d}  {ok}")
        if r["stop_reason"]:
            print(f"  real hand stopped: {r['stop_reason']}")


if __name__ == "__main__":
    main()
