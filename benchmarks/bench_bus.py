"""A 10 Hz control loop on the servo bus, against the emulator in its own process.

Each tick reads both servos (one sync read of present current .. present
temperature, 21 bytes each) and writes both goal positions (one sync write),
first on the bare `ServoBus`, then through `RealHand.observe()` +
`RealHand.apply()` (the same two bus operations plus the safety checks; its
sync read starts at the Bus Watchdog register, 49 bytes each, so that a tick
sees a servo whose watchdog expired).
The emulator paces its replies by the bytes' time on the wire at the chosen
baud; the USB adapter's latency timer is not emulated (on a U2D2/USB2Dynamixel
set it to 1 ms: the default 16 ms can add up to 16 ms per reply).

Prints per baud: the busy time of a tick (mean, p95, max), the achieved period
(mean, max) and the headroom 1 - p95 busy / 100 ms, against the target
(>= 50 % headroom) and the wire time alone.

    python benchmarks/bench_bus.py                   # 57,600 and 1,000,000 baud, 100 ticks each
    python benchmarks/bench_bus.py --ticks 30 --bauds 57600

With `--lost P` it measures instead how often a tick's sync read gives up
("no answer" after the retries) when the emulator drops each status packet
with probability P: `ServoBus.sync_read` against the baseline of the SDK's
own exchange (`syncReadTx` + `readRx` per servo) repeated whole, same
retries, same emulator, same run. Independent losses allow, per sync read of
two servos with 2 retries, 1 - (1 - P^3)^2 when only the missing servo is
asked again and (1 - (1 - P)^2)^3 when the whole exchange is. `--load K`
adds K busy processes.

    python benchmarks/bench_bus.py --lost 0.05 --transactions 3000
    python benchmarks/bench_bus.py --lost 0.2 --transactions 1000 --load 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from handplan.hardware.servos.bus import ServoBus
from handplan.hardware.servos.ticks import load_calibration
from handplan.hardware.real_hand import TICK_BLOCK, open_real_hand
from handplan.stopping import run_script

PERIOD = 0.1
TARGET_HEADROOM = 0.5
READ_BYTES = 21  # present_current (126) .. present_temperature (146)


def wire_ms(baud: int) -> float:
    """Bytes of one tick on the wire: sync read instruction + 2 status packets + sync write, 10 bits each."""
    sync_read = 14 + 2
    replies = 2 * (11 + READ_BYTES)
    sync_write = 14 + 2 * (1 + 4)
    return (sync_read + replies + sync_write) * 10 / baud * 1000


def start_emulator(baud: int, faults: str | None = None) -> tuple[subprocess.Popen, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "handplan.cli", "hand", "emulate", "--baud", str(baud),
                             "--sim", "cyl35"] + (["--faults", faults] if faults else []),
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    return proc, proc.stdout.readline().strip()


def sdk_sync_read(bus: ServoBus, ids, first: str, last: str) -> bool:
    """The baseline: the SDK's sync read exchange, repeated whole up to `bus.retries` times."""
    import dynamixel_sdk as sdk

    from handplan.hardware.servos.control_table import block

    addr, length = block(first, last)
    for _ in range(1 + bus.retries):
        result = bus._ph.syncReadTx(bus._port, addr, length, ids, len(ids), False)
        for i in ids:
            if result != sdk.COMM_SUCCESS:
                break
            _, result, _ = bus._ph.readRx(bus._port, i, length)
        if result == sdk.COMM_SUCCESS:
            return True
    return False


def bench_lost(baud: int, lost: float, transactions: int, load: int) -> dict:
    from handplan.hardware.servos.bus import CommunicationError

    cal = load_calibration()
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(load)]
    proc, port = start_emulator(baud, f"lost={lost},seed=1")
    out = {"baud": baud, "lost": lost, "transactions": transactions, "load": load}
    try:
        with ServoBus(port, baud) as bus:
            bus.sync_read(cal.ids, *TICK_BLOCK)  # the emulator's first answers come while it warms up
            baseline = given_up = 0
            for _ in range(transactions):  # alternating, so both sides see the same load
                baseline += not sdk_sync_read(bus, cal.ids, *TICK_BLOCK)
                try:
                    bus.sync_read(cal.ids, *TICK_BLOCK)
                except CommunicationError:
                    given_up += 1
            out["baseline"], out["bus"] = baseline / transactions, given_up / transactions
    finally:
        proc.terminate()
        proc.wait(timeout=5)
        for b in burners:
            b.kill()
            b.wait()
    out["independent_whole"] = (1 - (1 - lost) ** 2) ** 3
    out["independent_missing"] = 1 - (1 - lost ** 3) ** 2
    return out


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
            stopped = None if hand.stop_reason is None else str(hand.stop_reason)
    finally:
        proc.terminate()
        proc.wait(timeout=5)
    return {"baud": baud, "wire_ms": wire_ms(baud), "bus": raw, "real_hand": real, "stop_reason": stopped}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=100)
    ap.add_argument("--bauds", default="57600,1000000")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--lost", type=float, help="measure give-ups at this lost-reply probability instead")
    ap.add_argument("--transactions", type=int, default=2000, help="sync reads per side with --lost")
    ap.add_argument("--load", type=int, default=0, help="busy processes to run beside it with --lost")
    args = ap.parse_args()
    if args.lost is not None:
        results = [bench_lost(int(b), args.lost, args.transactions, args.load) for b in args.bauds.split(",")]
        if args.json:
            print(json.dumps(results, default=float))
            return
        print(f"sync reads of two servos given up ('no answer' after 2 retries), lost={args.lost}, "
              f"{args.transactions} each, {args.load} busy processes beside")
        print(f"{'baud':>9} {'SDK exchange':>13} {'ServoBus':>9} {'indep. whole':>13} {'indep. missing':>15} "
              f"{'300-tick run stops (SDK / ServoBus)':>36}")
        for r in results:
            runs = [1 - (1 - r[k]) ** 300 for k in ("baseline", "bus")]
            print(f"{r['baud']:>9} {r['baseline']:13.4%} {r['bus']:9.4%} {r['independent_whole']:13.4%} "
                  f"{r['independent_missing']:15.4%} {runs[0]:17.0%} / {runs[1]:.0%}")
        return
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
    sys.exit(run_script(main, "bench_bus"))
