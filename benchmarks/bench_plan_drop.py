"""P(drop) along mean and robust plans through the failure gate: the gate's balanced P(fail) multiplied
along the plan beside its per-step P(drop) (`FailureGate.step_drop`), on drop-prone scenarios of one object.

    python benchmarks/bench_plan_drop.py cyl35_edge_left,cyl35_narrow_gap,cyl35_deep_pocket,cyl35_open_right

The object's model and gate are the drop-prone benchmark's (`bench_drop_prone.py`), cached in its cache
folder (built on first use: a few minutes).
"""
import sys
import time

from handplan.bench.drop_prone import (DEFAULT_CACHE, DropProneConfig, benchmark_scenario, ensemble_for, gate_for,
                                       make_plans)
from handplan.errors import InputError
from handplan.failure import FailureGate
from handplan.scenario import DROP_PRONE_DIR, load_scenario
from handplan.stopping import check, run_script



def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    names = [n.strip() for n in (argv[0] if argv else "cyl35_edge_left,cyl35_deep_pocket").split(",") if n.strip()]
    scenarios = [load_scenario(DROP_PRONE_DIR / f"{n}.yaml") for n in names]
    objects = {sc.profile().name for sc in scenarios}
    if len(objects) != 1:
        raise InputError("scenarios", None, f"expected scenarios of one object, got {', '.join(sorted(objects))}")
    run(scenarios, objects.pop())
    return 0


def run(scenarios, obj: str) -> None:
    config = DropProneConfig(workers=1)
    t0 = time.time()
    gate_path = gate_for(obj, DEFAULT_CACHE, config)
    model = ensemble_for(obj, DEFAULT_CACHE, config)
    g = FailureGate.load(gate_path)
    base = g.classifier.info.get("base_rate")
    print(f"gate {g.classifier.name}: per-step {g.per_step}, fail fraction before balancing "
          f"{'unknown' if base is None else f'{base:.5f}'}, k_before {g.classifier.info.get('k_before')} "
          f"({time.time() - t0:.0f} s)", flush=True)
    for sc in scenarios:
        sc = benchmark_scenario(sc, model, gate_path)
        for kind in ("mean", "robust"):
            (p,) = make_plans(sc, kind, 1, plan_gate=True)
            check()  # a stop signal ends the search with its best plan so far: not a row to print
            s = p.summary()
            drop = "n/a" if s["p_drop_total"] is None else f"{s['p_drop_total']:.4f}"
            print(f"{sc.name:20} {kind:6} exact {p.exact!s:5} steps {p.steps:4}  P(fail) max {s['p_fail_max']:.3f} "
                  f"mean {s['p_fail_mean']:.3f}  product of P(fail) {s['p_fail_total']:.3f}  P(drop) over the plan "
                  f"{drop}", flush=True)


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_plan_drop"))
