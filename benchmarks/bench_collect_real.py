"""`handplan collect --real`, unattended, on the servo emulator with the synthetic camera and the emulated reset.

The emulator runs in this process (its sim is the ground truth: when the
object really dropped); the collector is the `handplan` command in its own
process, exactly as on the bench. The emulator only offers the object again
when the collector's reset asks (`reoffer="request"`), so every regrasp is the
reset's doing. Steps:

1. collect N transitions, SIGINT mid-episode at about 40 %, then `--resume`
   to the end: transitions lost or repeated across the interruption (target 0),
   torque off after each exit;
2. the achieved control rate over every step of every episode (target
   >= 9.5 Hz at the 100 ms period), and the late / missing / marker-lost steps;
3. drops: every episode that ended with the object lost, against the emulated
   sim's own drop time: the detection delay in control steps (target <= 2);
   exploration at 10 Hz rarely drops the object, so `--drop-paths D` paths
   that open the hand until it falls (each from a fresh grasp) add drops;
4. K test paths recorded the same way (`--validation-paths K`, RUM .pkl);
5. `handplan train nn` on the dataset, `handplan evaluate` on the test paths,
   beside two baselines measured here on the same paths (the object staying
   still, constant velocity).

    python benchmarks/bench_collect_real.py                            # 20,000 transitions (~40 min at 10 Hz)
    python benchmarks/bench_collect_real.py --transitions 2000 --paths 2 --epochs 20
    python benchmarks/bench_collect_real.py --drops-only --drop-paths 8   # step 3 alone
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from handplan.bench import evaluate as ev
from handplan.data.dataset import Dataset
from handplan.data.paths import paths_from_file
from handplan.emulator.server import ServoEmulator
from handplan.hardware.hand import StopReason
from handplan.hardware.real_hand import open_real_hand
from handplan.stopping import run_script

PERIOD = 0.1
TARGET_HZ = 9.5
TARGET_DROP_STEPS = 2
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def cli(*args) -> list[str]:
    return [sys.executable, "-m", "handplan.cli", *map(str, args)]


def wait_for(cond, timeout: float, poll: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll)
    return cond()


def torque_off(emu) -> bool:
    return wait_for(lambda: not any(s.torque_enabled for s in emu.servos.values()), 5.0, 0.02)


def chunks_of(partial: Path) -> Dataset | None:
    files = sorted(partial.glob("chunk_*.npz"))
    return Dataset.concatenate([Dataset.load(f) for f in files]) if files else None


def collect_interrupted(emu, base: list[str], out: Path, n: int, chunk: int, at: float, work: Path) -> dict:
    """Collect with a SIGINT mid-episode, then --resume: the final dataset and what crossed the interruption."""
    partial = out.with_name(out.name + ".partial")
    err = work / "collect_1.err"
    t0 = time.monotonic()
    proc = subprocess.Popen(base, stdout=subprocess.PIPE, stderr=open(err, "w"), text=True, env=ENV)
    # interrupt once ~`at` of the run is on disk, a few steps into an episode
    wanted = max(1, int(at * n) // chunk)
    assert wait_for(lambda: len(list(partial.glob("chunk_*.npz"))) >= wanted or proc.poll() is not None, 4 * n * PERIOD
                    + 600), err.read_text()
    episodes = err.read_text().count("grasped, collecting")
    wait_for(lambda: err.read_text().count("grasped, collecting") > episodes or proc.poll() is not None, 600)
    packets = emu.stats["packets"]
    wait_for(lambda: emu.stats["packets"] >= packets + 10 or proc.poll() is not None, 30, 0.01)
    if proc.poll() is not None:
        raise SystemExit(f"the collector stopped early: {err.read_text()[-2000:]}")
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    first_s = time.monotonic() - t0
    text = err.read_text()
    m = re.search(r"stopped: (\d+) transitions recorded", text)
    recorded = int(m.group(1)) if m else -1
    under_way = re.search(r"the episode under way: (\d+) steps", text)
    torque_after_sigint = torque_off(emu)
    kept = chunks_of(partial)
    t1 = time.monotonic()
    r = subprocess.run(base + ["--resume", "--json"], capture_output=True, text=True, env=ENV)
    if r.returncode != 0:
        raise SystemExit(f"the resumed run failed: {r.stderr[-2000:]}")
    second_s = time.monotonic() - t1
    final = Dataset.load(out)
    k = len(kept)
    return {
        "dataset": final, "summary": json.loads(r.stdout), "seconds": first_s + second_s,
        "sigint_exit": proc.returncode, "recorded_before_sigint": recorded, "on_disk_after_sigint": k,
        "episode_under_way_steps": int(under_way.group(1)) if under_way else 0,
        "lost_at_sigint": recorded - k,
        "kept_rows_unchanged": bool(np.array_equal(final.time_stamps[:k], kept.time_stamps)
                                    and np.array_equal(final.states[:k], kept.states, equal_nan=True)),
        "duplicated": len(final) - len(np.unique(final.time_stamps)),
        "torque_off_after_sigint": torque_after_sigint, "torque_off_after_resume": torque_off(emu),
    }


def bare_servo_loop(emu, baud: int, ticks: int = 100) -> dict:
    """The baseline: the same emulator, a bare 10 Hz observe/apply loop without camera or collector."""
    with open_real_hand(emu.path, baud, guard_exit=False) as hand:
        hand.reset()
        stamps, tick = [], time.monotonic()
        for _ in range(ticks):
            hand.observe()
            hand.apply((0.0, 0.0))
            stamps.append(time.monotonic())
            tick += PERIOD
            time.sleep(max(0.0, tick - time.monotonic()))
    periods = np.diff(stamps)
    return {"rate_hz": 1.0 / float(periods.mean()), "period_p95_ms": 1e3 * float(np.percentile(periods, 95))}


def control_rate(data: Dataset) -> dict:
    periods = np.concatenate([np.diff(ep.time_stamps) for ep in data.episodes() if len(ep) > 1])
    flags = data.step_flags
    return {
        "steps": int(len(data)), "rate_hz": 1.0 / float(periods.mean()),
        "period_median_ms": 1e3 * float(np.median(periods)),
        "period_p95_ms": 1e3 * float(np.percentile(periods, 95)), "period_max_ms": 1e3 * float(periods.max()),
        "late": int((flags & 1 != 0).sum()), "missing": int((flags & 2 != 0).sum()),
        "marker_lost": int((flags & 4 != 0).sum()),
    }


def drop_delays(data: Dataset, drops_unix: np.ndarray) -> dict:
    """Each episode that ended with the object lost, against the emulated sim's drop: delay in steps."""
    ends = data.metadata.get("episode_ends") or {}
    delays, without_truth, missed = [], 0, 0
    for ep in data.episodes():
        reason = ends.get(str(ep.episode_number)) or ""
        start, seen = ep.time_stamps[0], ep.time_stamps[-1] + PERIOD  # the observation after the last step
        inside = drops_unix[(drops_unix >= start) & (drops_unix <= seen + 1.0)]
        if StopReason.parse(reason).is_drop:
            if len(inside):
                delays.append((seen - inside[0]) / PERIOD)
            else:
                without_truth += 1  # ended as a drop the sim did not (yet) call one
        elif np.any((drops_unix >= start) & (drops_unix < seen - TARGET_DROP_STEPS * PERIOD)):
            missed += 1  # the sim dropped the object and the episode went on
    d = np.asarray(delays)
    return {"drops_detected": len(d), "delay_steps_median": round(float(np.median(d)), 2) if len(d) else None,
            "delay_steps_max": round(float(d.max()), 2) if len(d) else None,
            "within_2_steps": int((d <= TARGET_DROP_STEPS + 0.5).sum()),
            "ended_as_drop_without_sim_drop": without_truth, "missed_drops": missed}


def opening_drops(emu, real: tuple, offset: float, count: int, work: Path) -> dict:
    """`count` test paths opening the hand (-1.5, -1.5) until the object falls, from fresh grasps: drop delays."""
    from handplan.data.rum import write_validation_paths
    from handplan.data.transitions import Episode

    seqs = work / "opening_paths.pkl"
    n = 150
    opening = Episode(np.zeros((n, 13)), np.tile([-1.5, -1.5], (n, 1)), np.zeros((n, 13)))
    write_validation_paths(seqs, [opening] * count, "opening")
    out = work / "opening_paths.npz"
    r = subprocess.run(cli("collect", *real, "--replay", seqs, "--out", out, "--json"), capture_output=True,
                       text=True, env=ENV)
    if r.returncode != 0:
        raise SystemExit(f"the opening paths failed: {r.stderr[-2000:]}")
    data = Dataset.load(out)
    return dict(drop_delays(data, np.asarray(emu.drops) + offset), paths=data.n_episodes, torque_off=torque_off(emu))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--transitions", type=int, default=20_000)
    p.add_argument("--chunk", type=int, default=500)
    p.add_argument("--max-episode-steps", type=int, default=300)
    p.add_argument("--strategy", default="shoot", choices=("naive", "shoot"))
    p.add_argument("--paths", type=int, default=3, help="test paths to record")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--interrupt-at", type=float, default=0.4)
    p.add_argument("--baud", type=int, default=1_000_000)
    p.add_argument("--object", default="cyl35")
    p.add_argument("--work", help="folder for the files (default: a temporary one)")
    p.add_argument("--drop-paths", type=int, default=5, help="paths opening the hand until the object falls")
    p.add_argument("--drops-only", action="store_true", help="only the drop paths (step 3)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_collect_real_"))
    work.mkdir(parents=True, exist_ok=True)
    out = work / f"{args.object}_emulated.npz"
    paths_file = work / f"testpaths_{args.object}_emulated_d_v0.pkl"
    model = work / f"{args.object}_emulated_nn.npz"
    report: dict = {"transitions": args.transitions, "work": str(work), "load_average": os.getloadavg()}
    with ServoEmulator(baud=args.baud, sim=args.object, reoffer="request") as emu:
        report["bare_loop"] = bare_servo_loop(emu, args.baud)
        offset = time.time() - time.monotonic()
        real = ("--real", "--port", emu.path, "--baud", args.baud, "--camera", "synthetic", "--reset", "emulator",
                "--object", args.object)
        if args.drops_only:
            report["opening_drops"] = d = opening_drops(emu, real, offset, args.drop_paths, work)
            print(f"drops on {d['paths']} paths opening the hand: {d['drops_detected']} seen, delay vs the sim's "
                  f"drop median {d['delay_steps_median']} steps, max {d['delay_steps_max']} (target <= "
                  f"{TARGET_DROP_STEPS}); {d['within_2_steps']} within 2 steps; {d['missed_drops']} missed; "
                  f"torque off {d['torque_off']}")
            if args.json:
                print(json.dumps(report, default=float))
            return 0
        base = cli("collect", *real, "--transitions", args.transitions, "--chunk", args.chunk,
                   "--max-episode-steps", args.max_episode_steps, "--strategy", args.strategy, "--out", out)
        run = collect_interrupted(emu, base, out, args.transitions, args.chunk, args.interrupt_at, work)
        data = run.pop("dataset")
        session = run.pop("summary")["run"]
        report["collect"] = dict(run, transitions=len(data), episodes=data.n_episodes,
                                 end_reasons_resumed_session=session["end_reasons"],
                                 grasp_failures_resumed_session=session["grasp_failures"])
        report["control"] = control_rate(data)
        report["drops"] = drop_delays(data, np.asarray(emu.drops) + offset)
        report["load_average_after_collect"] = os.getloadavg()
        t0 = time.monotonic()
        r = subprocess.run(cli("collect", *real, "--validation-paths", args.paths, "--out", paths_file, "--json"),
                           capture_output=True, text=True, env=ENV)
        if r.returncode != 0:
            raise SystemExit(f"recording the test paths failed: {r.stderr[-2000:]}")
        rec = json.loads(r.stdout)
        report["test_paths"] = {"paths": rec["paths"], "transitions": rec["transitions"], "dropped": rec["failures"],
                                "seconds": round(time.monotonic() - t0, 1), "torque_off": torque_off(emu)}
        if args.drop_paths:
            report["opening_drops"] = opening_drops(emu, real, offset, args.drop_paths, work)
    t0 = time.monotonic()
    r = subprocess.run(cli("train", "nn", "--data", out, "--out", model, "--epochs", args.epochs, "--json"),
                       capture_output=True, text=True, env=ENV)
    if r.returncode != 0:
        raise SystemExit(f"training failed: {r.stderr[-2000:]}")
    report["train_seconds"] = round(time.monotonic() - t0, 1)
    horizons = "10,50,100"
    r = subprocess.run(cli("evaluate", "--model", model, "--paths", paths_file, "--horizons", horizons, "--json"),
                       capture_output=True, text=True, env=ENV)
    if r.returncode != 0:
        raise SystemExit(f"evaluate failed: {r.stderr[-2000:]}")
    by_h = json.loads(r.stdout)["files"][str(paths_file)]["by_horizon"]
    hs = [int(h) for h in horizons.split(",")]
    eval_paths = paths_from_file(paths_file)
    baselines = {name: ev.rollout_errors(None, eval_paths, hs, positions=fn).median()
                 for name, fn in (("still", ev.still_positions), ("constant_velocity", ev.constant_velocity_positions))}
    report["evaluate"] = {str(h): {"nn": by_h[str(h)]["median"] if str(h) in by_h else None,
                                   **{k: v[h] for k, v in baselines.items()}} for h in hs}
    _print(report, args)
    if args.json:
        print(json.dumps(report, default=float))
    return 0


def _print(r: dict, args) -> None:
    c, ctl, d, tp = r["collect"], r["control"], r["drops"], r["test_paths"]
    per_tr = c["seconds"] / max(c["transitions"], 1)
    print(f"collect --real on the emulator + synthetic camera, reset by the emulator, {args.strategy}, "
          f"{c['transitions']} transitions in {c['episodes']} episodes, {c['seconds']:.0f} s "
          f"({per_tr * 1e3:.0f} ms per transition with grasps and resets; 20,000 would take "
          f"{20_000 * per_tr / 3600:.1f} h)")
    b = r["bare_loop"]
    print(f"  machine load average {r['load_average'][0]:.1f} before, {r['load_average_after_collect'][0]:.1f} after "
          f"collecting; baseline: a bare observe/apply loop on the same emulator {b['rate_hz']:.2f} Hz "
          f"(p95 period {b['period_p95_ms']:.1f} ms)")
    print(f"  control rate {ctl['rate_hz']:.2f} Hz (target >= {TARGET_HZ}); "
          f"period median {ctl['period_median_ms']:.1f} "
          f"ms, p95 {ctl['period_p95_ms']:.1f} ms, max {ctl['period_max_ms']:.0f} ms; flagged steps: late "
          f"{ctl['late']}, missing {ctl['missing']}, marker lost {ctl['marker_lost']}")
    print(f"  SIGINT mid-episode (exit {c['sigint_exit']}, {c['episode_under_way_steps']} steps under way): "
          f"{c['recorded_before_sigint']} recorded, {c['on_disk_after_sigint']} on disk -> lost {c['lost_at_sigint']}; "
          f"after --resume: duplicated {c['duplicated']}, kept rows unchanged {c['kept_rows_unchanged']} (target 0/0)")
    print(f"  torque off after SIGINT {c['torque_off_after_sigint']}, after the resumed run "
          f"{c['torque_off_after_resume']}, after the test paths {tp['torque_off']}")
    print(f"  drops: {d['drops_detected']} seen, delay vs the sim's drop median {d['delay_steps_median']} steps, max "
          f"{d['delay_steps_max']} (target <= {TARGET_DROP_STEPS}); {d['within_2_steps']} within 2 steps; "
          f"{d['ended_as_drop_without_sim_drop']} ended as a drop without a sim drop; {d['missed_drops']} missed")
    o = r.get("opening_drops")
    if o:
        print(f"  drops on {o['paths']} paths opening the hand: {o['drops_detected']} seen, delay median "
              f"{o['delay_steps_median']} steps, max {o['delay_steps_max']}; {o['within_2_steps']} within 2 steps; "
              f"{o['missed_drops']} missed; torque off {o['torque_off']}")
    print(f"  end reasons (resumed session): {c['end_reasons_resumed_session']}; grasp failures "
          f"{c['grasp_failures_resumed_session']}")
    print(f"  test paths: {tp['paths']} recorded ({tp['transitions']} transitions, {tp['dropped']} dropped) in "
          f"{tp['seconds']:.0f} s; nn trained in {r['train_seconds']:.0f} s")
    print("  evaluate on those paths, median position RMSE (mm):  horizon  nn  still  constant-velocity")
    for h, row in r["evaluate"].items():
        nn = "n/a" if row["nn"] is None else f"{row['nn']:.2f}"
        print(f"    H={h:>4}  {nn:>7}  {row['still']:7.2f}  {row['constant_velocity']:7.2f}")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_collect_real"))
