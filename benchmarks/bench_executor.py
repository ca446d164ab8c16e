"""Scaling `collect` out: 1 -> 2 workers on the local pool and on Ray, per-task overhead, data per episode,
and what a cluster of N nodes should give from those measurements.

    OMP_NUM_THREADS=1 python benchmarks/bench_executor.py                  # 20,000 transitions, local and Ray
    python benchmarks/bench_executor.py --transitions 50000 --no-ray
    python benchmarks/bench_executor.py --cores-per-node 16 --nodes 1,4,16,64

Wall-clock scaling needs idle cores: on a machine shared with other work,
the workers' own CPU time tells what each core delivers (transitions per
CPU second) and the utilisation how much of the cores they got.

The cluster estimate: each core collects at the measured transitions per
CPU second (2 workers); the driver consumes one task per episode at the
measured per-task cost and receives the measured bytes per episode over
`--network-mbps`; the estimate is the smallest of the cores' rate, the
driver's task rate x transitions per episode, and the network's rate. It
assumes nodes with cores as fast as this machine's.
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

from handplan.collection.sim import CollectionConfig, collect, run_episode
from handplan.executor import get_executor
from handplan.stopping import run_script


def noop(x):
    return x


def timed_episode(task):
    """An episode as `collect` runs it, with the worker's CPU and wall seconds for it."""
    config, index = task
    wall, cpu = time.perf_counter(), time.process_time()
    episode = run_episode(config, index)
    return 0 if episode is None else len(episode), time.process_time() - cpu, time.perf_counter() - wall


def episode_cpu(spec: str, workers: int, config: CollectionConfig, episodes: int) -> tuple[float, float, float]:
    """(wall s, worker CPU s, transitions) of `episodes` episodes, workers already running."""
    with get_executor(spec, workers) as ex:
        list(ex.map(noop, range(2 * workers)))
        t0 = time.perf_counter()
        results = list(ex.map(timed_episode, [(config, i) for i in range(episodes)]))
        wall = time.perf_counter() - t0
    return wall, sum(r[1] for r in results), sum(r[0] for r in results)


def collect_time(config: CollectionConfig, spec: str, workers: int) -> tuple[float, float]:
    """(wall s of the collection itself, s to start the executor)."""
    t0 = time.perf_counter()
    with get_executor(spec, workers) as ex:
        started = time.perf_counter()
        list(ex.map(noop, range(2 * workers)))  # workers up before the clock starts
        t1 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            collect(config, Path(tmp) / "bench.npz", executor=ex)
        return time.perf_counter() - t1, started - t0


def task_overhead(spec: str, workers: int, tasks: int = 2000) -> float:
    """Seconds per trivial task, workers already running (the driver's cost of one task)."""
    with get_executor(spec, workers) as ex:
        list(ex.map(noop, range(4 * workers)))
        t0 = time.perf_counter()
        for _ in ex.map(noop, range(tasks)):
            pass
        return (time.perf_counter() - t0) / tasks


def episode_payload(config: CollectionConfig, episodes: int = 10) -> tuple[float, float, float]:
    """(mean bytes of one episode's result as sent back, mean transitions per episode,
    the driver's s per transition to chunk and write them)."""
    from handplan.data.dataset import Dataset

    sizes, kept = [], []
    for i in range(episodes):
        ep = run_episode(config, i)
        if ep is None:
            continue
        sizes.append(len(pickle.dumps((0, i, ep), protocol=pickle.HIGHEST_PROTOCOL)))
        kept.append(ep)
    n = sum(len(e) for e in kept)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        Dataset.from_episodes(kept, {"object": config.object}).save(Path(tmp) / "chunk.npz")  # a chunk
        Dataset.from_episodes(kept, {"object": config.object}).save(Path(tmp) / "out.npz")  # the dataset
        write = (time.perf_counter() - t0) / n
    return sum(sizes) / len(sizes), n / len(kept), write


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--transitions", type=int, default=20_000)
    ap.add_argument("--object", default="cyl35")
    ap.add_argument("--no-ray", action="store_true", help="local pool only")
    ap.add_argument("--episodes", type=int, default=16, help="episodes of the CPU-time measurement")
    ap.add_argument("--nodes", default="1,4,16,64", help="cluster sizes to estimate")
    ap.add_argument("--cores-per-node", type=int, default=2)
    ap.add_argument("--network-mbps", type=float, default=1000.0, help="driver's network bandwidth for the estimate")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    config = CollectionConfig(object=args.object, transitions=args.transitions, seed=0)
    specs = ["local"] + ([] if args.no_ray else ["ray"])
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"collect {args.transitions:,} transitions of {args.object}; {os.cpu_count()} cores, "
          f"load average {load:.1f} at start")
    print(f"{'executor':10s} {'workers':>7s} {'start (s)':>10s} {'collect (s)':>12s} {'tr/s':>8s} {'speed-up':>9s} "
          f"{'efficiency':>10s}")
    rates = {}
    for spec in specs:
        base = None
        for workers in (1, 2):
            try:
                seconds, start = collect_time(config, spec, workers)
            except Exception as exc:  # noqa: BLE001 - e.g. Ray not installed: say so and go on
                print(f"{spec:10s} {workers:7d}   skipped: {exc}")
                break
            rate = args.transitions / seconds
            base = base or rate
            rates[(spec, workers)] = rate
            print(f"{spec:10s} {workers:7d} {start:10.1f} {seconds:12.1f} {rate:8.0f} {rate / base:9.2f} "
                  f"{rate / base / workers:10.2f}")

    print("\nthe same episodes with the CPU time the workers spent on them (utilisation = worker CPU s / "
          "(workers x wall s);\nbelow 1 when the executor starves its workers or other processes take the cores)")
    print(f"{'executor':10s} {'workers':>7s} {'wall (s)':>9s} {'CPU (s)':>8s} {'tr/s':>7s} {'tr/s per CPU s':>15s} "
          f"{'utilisation':>11s}")
    per_core = {}
    for spec in specs:
        for workers in (1, 2):
            if (spec, workers) not in rates:
                continue
            wall, cpu, n = episode_cpu(spec, workers, config, args.episodes)
            per_core[(spec, workers)] = n / cpu
            print(f"{spec:10s} {workers:7d} {wall:9.1f} {cpu:8.1f} {n / wall:7.0f} {n / cpu:15.0f} "
                  f"{cpu / (workers * wall):11.2f}")

    overhead = {}
    for spec in specs:
        try:
            overhead[spec] = task_overhead(spec, 2)
        except Exception:  # noqa: BLE001
            continue
        print(f"per-task overhead, {spec}, 2 workers: {overhead[spec] * 1e3:.2f} ms "
              f"({1 / overhead[spec]:.0f} tasks/s through the driver)")
    size, length, write = episode_payload(config)
    print(f"data per episode: {size / 1e3:.0f} kB for {length:.0f} transitions ({size / length:.0f} B/transition); "
          f"the driver writes {1 / write:.0f} transitions/s (chunks and dataset)")

    print(f"\ncluster estimate ({args.cores_per_node} cores per node like this machine's, "
          f"{args.network_mbps:g} Mbit/s at the driver)")
    if "ray" not in overhead:
        print("(needs the Ray measurements)")
    print(f"{'executor':10s} {'nodes':>6s} {'cores':>6s} {'tr/s (cores)':>13s} {'tr/s (driver)':>14s} "
          f"{'tr/s (net)':>11s} {'expected tr/s':>14s} {'300k tr in':>11s}")
    for spec in specs:
        if (spec, 2) not in per_core or spec not in overhead or spec == "local":  # a pool is one machine
            continue
        core_rate = per_core[(spec, 2)]  # an unshared core of a node like this one
        driver = 1.0 / (overhead[spec] / length + write)
        network = args.network_mbps * 1e6 / 8 / (size / length)
        for nodes in (int(n) for n in args.nodes.split(",")):
            cores = nodes * args.cores_per_node
            compute = cores * core_rate
            expected = min(compute, driver, network)
            print(f"{spec:10s} {nodes:6d} {cores:6d} {compute:13.0f} {driver:14.0f} {network:11.0f} {expected:14.0f} "
                  f"{300_000 / expected:10.1f}s")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_executor"))
