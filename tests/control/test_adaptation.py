"""Online adaptation while tracking: the residual, re-identification, the drifting sim hand, track --adapt, compare +adapt."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from handplan.control.adaptation import AdaptSettings, OnlineResidual, residual_for
from handplan.control.predictor import StepPredictor
from handplan.control.drift import Drift, drifting_hand, parse_drift
from handplan.dynamics import load_model
from handplan.errors import InputError
from handplan.hardware.sim_hand import SimHand
from handplan.layout import COLUMN_INDEX, DISCRETE_ACTIONS
from handplan.planners import plan
from handplan.scenario import scenario_from_dict
from handplan.scenario_start import scenario_start

from cli_runs import run_cli  # noqa: E402  (tests/ is on sys.path)
from scenario_fixtures import SMALL  # noqa: E402


@pytest.fixture(scope="module")
def small():
    sc = scenario_from_dict(SMALL, "<small>")
    p = plan(sc, model="sim", seed=0)
    assert p.exact
    return sc, p


@pytest.fixture(scope="module")
def nn(small_nn):
    return load_model(small_nn)


def held_rows(sc, actions):
    """Rows of the sim hand holding the scenario's object under `actions` (states the model knows)."""
    planar, first, _ = scenario_start(sc)
    hand = SimHand.holding(planar)
    rows = [hand.observe()]
    for a in actions:
        assert hand.apply(a).ok
        rows.append(hand.observe())
    return np.array(rows), first


def biased_hand(model, predictor, row, action, bias, gain):
    """The next row of a 'hand' that is the model plus a known error: bias + gain @ action."""
    f = predictor.features_of(row)
    nxt = model.predict_features(f, action[None], predictor.ctx)[0] + bias + gain @ action
    out = np.array(row, dtype=float)
    out[predictor.fidx] = nxt
    return out


@pytest.mark.parametrize("terms", ["bias", "linear"])
def test_the_residual_learns_a_known_error_of_the_model(small, nn, terms):
    sc, _ = small
    rng = np.random.default_rng(0)
    actions = DISCRETE_ACTIONS[rng.integers(0, len(DISCRETE_ACTIONS), 80)]
    rows, first = held_rows(sc, actions)
    k = len(nn.features)
    bias = np.zeros(k)
    bias[:2] = (0.25, -0.15)  # the object lands 0.25 mm right and 0.15 mm low of the prediction
    bias[2:] = 3 * nn.norm["y_std"][2:]
    gain = np.zeros((k, 2))
    if terms == "linear":
        gain[0] = (0.2, -0.2)  # x moves 0.2 mm more per unit of (-1, 1): a weaker finger, say
    pred = StepPredictor(nn, first)
    pred.adapt(residual_for(nn, AdaptSettings(terms=terms)))
    before, after = [], []
    for t, (row, a) in enumerate(zip(rows[:-1], actions)):
        observed = biased_hand(nn, pred, row, a, bias, gain)
        got = pred.next_positions(row, a[None])[0]
        err = np.hypot(*(got - observed[:2]))
        (before if t < 10 else after).append(err)
        pred.observe(row, a, observed)
    stats = pred.adapter.stats()
    true_err = np.hypot(bias[0] + gain[0] @ actions.T, bias[1] + gain[1] @ actions.T).mean()
    assert stats["pred_error_base_mm"] == pytest.approx(true_err, rel=1e-6)
    # the correction removes the error (but for the ridge's shrinkage over ~10 steps' memory)
    assert np.mean(after[-30:]) < 0.15 * true_err
    assert stats["pred_error_corrected_mm"] < 0.3 * stats["pred_error_base_mm"]
    # the rollout (MPPI's question) is corrected the same way, step after step
    seq = DISCRETE_ACTIONS[rng.integers(0, 8, (3, 5))]
    want = np.empty((3, 5, 2))
    f = np.repeat(pred.features_of(rows[-1]), 3, axis=0)
    for t in range(5):
        f = nn.predict_features(f, seq[:, t], pred.ctx) + bias + seq[:, t] @ gain.T
        want[:, t] = f[:, [pred.ix, pred.iy]]
    corrected = np.abs(pred.rollout_positions(rows[-1], seq) - want).max()
    plain = np.abs(StepPredictor(nn, first).rollout_positions(rows[-1], seq) - want).max()
    assert corrected < 0.2 * plain


def test_the_mpc_casadi_step_adds_the_same_correction(nn):
    pred = StepPredictor(nn, np.r_[30.0, 100.0, np.zeros(9), 120.0, -110.0])
    res = residual_for(nn)
    pred.adapt(res)
    res.theta = np.random.default_rng(1).normal(0, 0.05, res.theta.shape)
    f = np.array([[31.0, 101.0, 100.0, -100.0]])[:, :len(nn.features)]
    u = np.array([[0.5, -1.0]])
    want = nn.predict_features(f, u, pred.ctx) + res.correction(f, u)
    step = pred.casadi_step("MX")
    args = [f[0], u[0]] + ([pred.ctx.ravel()] if pred.ctx is not None else []) + [pred.casadi_theta()]
    assert np.allclose(np.asarray(step(*args)).ravel(), want[0], atol=1e-9)


def constant_residual_run(settings, b1, b2, jump=60, n=120, noise=0.02, seed=0):
    """An OnlineResidual fed a model error b1 + noise that jumps to b2 at step `jump`; returns it and
    its a-priori errors (mm) per step."""
    rng = np.random.default_rng(seed)
    res = OnlineResidual(in_scale=[20.0, 5.0, 2.0, 2.0], out_scale=[0.1, 0.1], settings=settings)
    errs = []
    for t in range(n):
        f, u = rng.normal([30.0, 100.0], [1.0, 1.0]), DISCRETE_ACTIONS[rng.integers(0, 8)]
        r = (b1 if t < jump else b2) + rng.normal(0, noise, 2)
        errs.append(float(np.hypot(*(r - res.correction(f[None], u[None])[0]))))
        res.update(f, u, np.zeros(2), r)
    return res, np.array(errs)


def test_reidentification_fires_when_the_error_jumps_and_forgets_the_old_hand():
    b1, b2 = np.array([0.1, -0.05]), np.array([-0.4, 0.3])
    # a long memory: without re-identification the old bias lingers; with it, the old steps are dropped
    slow = dict(window=80, forgetting=1.0, keep=0.0)
    res, errs = constant_residual_run(AdaptSettings(**slow), b1, b2)
    assert res.reidentifications == 1 and 60 <= res.reid_steps[0] <= 70
    assert res.reid_steps == constant_residual_run(AdaptSettings(), b1, b2)[0].reid_steps  # the defaults see it too
    still, _ = constant_residual_run(AdaptSettings(**slow), b1, b1)
    assert still.reidentifications == 0  # no jump, no re-identification
    never, errs_never = constant_residual_run(AdaptSettings(**slow, threshold=1e9), b1, b2)
    assert never.reidentifications == 0
    # twenty steps after the jump the re-identified fit is back to the noise; the other still remembers b1
    assert errs[85:].mean() < 0.06 < errs_never[85:].mean()


def test_adapt_settings_are_checked():
    assert AdaptSettings.from_options(True) == AdaptSettings()
    assert AdaptSettings.from_options({"window": 20, "forgetting": 0.8}).window == 20
    for bad, field in (({"window": 1}, "window"), ({"forgetting": 1.5}, "forgetting"),
                       ({"recent": 50}, "recent"), ({"terms": "cubic"}, "terms"), ({"speed": 2}, "speed"),
                       ({"window": "long"}, "window")):
        with pytest.raises(InputError, match=field):
            AdaptSettings.from_options(bad)


def test_the_sim_model_is_corrected_on_positions(small):
    from handplan.dynamics.model import SimModel

    sc, _ = small
    rows, first = held_rows(sc, [(1, 1)] * 12)
    sim = SimModel(sc.profile(), sc.hand)
    pred = StepPredictor(sim, first)
    pred.adapt(residual_for(sim))
    a = np.array([1.0, 1.0])
    shift = np.zeros(rows.shape[1])
    shift[[COLUMN_INDEX["x"], COLUMN_INDEX["y"]]] = (0.5, -0.3)  # the hand lands 0.5 mm right, 0.3 mm low
    for row in rows[:-1]:
        observed = sim.predict(row[None], a[None])[0] + shift
        pred.observe(row, a, observed)
    got = pred.next_positions(rows[-1], a[None])[0]
    want = sim.predict(rows[-1][None], a[None])[0, :2] + shift[:2]
    assert np.hypot(*(got - want)) < 0.1
    two = pred.rollout_positions(rows[-1], np.array([[a, a]]))[0]
    plain = sim.rollout(rows[-1], np.array([a, a]))[1:, :2]
    assert np.allclose(two - plain, [shift[:2], 2 * shift[:2]], atol=0.15)  # the corrections add up


def test_the_drifting_hand_changes_after_step_k_and_not_before(small):
    sc, _ = small
    actions = np.array([(1.0, 1.0), (-1.0, 1.0)] * 15)
    k = 10

    def run(drift):
        planar, _, _ = scenario_start(sc)
        hand = SimHand.holding(planar) if drift is None else drifting_hand(planar, drift)
        rows = [hand.observe()]
        for a in actions:
            assert hand.apply(a).ok
            rows.append(hand.observe())
        return np.array(rows), hand

    plain, _ = run(None)
    same, _ = run(Drift(k, 0.0))
    assert np.array_equal(plain, same)  # a change of nothing changes nothing: the grasp carries on
    for drift in (Drift(k, -0.5), Drift(k, 1.0, ("stiffness", "damping")), Drift(k, -0.5, ("tendon1",))):
        rows, hand = run(drift)
        assert np.array_equal(rows[:k + 1], plain[:k + 1]), drift
        assert not hand.dropped()
        loads = COLUMN_INDEX["load1"], COLUMN_INDEX["load2"]
        moved = np.abs(rows[k + 2:, :2] - plain[k + 2:, :2]).max()
        loaded = np.abs(rows[k + 2:, loads] - plain[k + 2:, loads]).max()
        assert moved > 0.2 or loaded > 5.0, (drift, moved, loaded)
    _, hand = run(Drift(k, -0.5, ("tendon1",)))
    gains = [f.tendon_gain for f in hand.params.fingers]
    assert sorted(gains) == [1000.0, 2000.0] and gains[1] == 1000.0  # actuator 1 drives the +x finger


def test_drift_text_is_checked():
    assert parse_drift("40:-0.3") == Drift(40, -0.3, ("tendon",))
    assert parse_drift("5:0.5:stiffness2,friction").params == ("stiffness2", "friction")
    for bad in ("40", "x:0.1", "40:-1", "-3:0.1", "40:0.1:springs", "40:0.1:tendon3"):
        with pytest.raises(InputError):
            parse_drift(bad)


def test_track_with_adapt_runs_end_to_end(tmp_path, small, small_nn, capsys):
    import yaml

    sc, p = small
    scen = tmp_path / "small.yaml"
    scen.write_text(yaml.safe_dump(SMALL))
    p.save(tmp_path / "plan.json")
    base = ["track", scen, "--plan", tmp_path / "plan.json", "--model", small_nn]
    run = run_cli(capsys, *base, "--adapt", "--adapt-window", "30", "--drift", "20:-0.4", "--json")
    assert run.returncode in (0, 1), run.stderr
    fig = json.loads(run.stdout)
    a = fig["adaptation"]
    assert a["updates"] == fig["steps"] and a["settings"]["window"] == 30
    assert a["pred_error_base_mm"] > 0 and math.isfinite(a["pred_error_corrected_mm"])
    assert fig["drift"] == "20:-0.4:tendon" and math.isfinite(fig["pred_error_after_drift_mm"])
    text = run_cli(capsys, *base, "--adapt")
    assert "adaptation:" in text.stdout and "re-identifications" in text.stdout, text.stderr
    for bad, why in ((["--adapt-window", "30"], "only applies with --adapt"),
                     (["--adapt", "--adapt-forgetting", "2"], "forgetting"),
                     (["--drift", "20:-3"], "FRACTION"),
                     (["--adapt", "--controller", "open-loop"], "no model to adapt")):
        r = run_cli(capsys, *base, *bad)
        assert r.returncode == 2 and why in r.stderr and "Traceback" not in r.stderr, (bad, r.stderr)


def test_compare_with_adapt_reports_both_under_a_drift(small, small_nn):
    from handplan.bench.compare import format_markdown, parse_controllers, run_compare

    sc, p = small
    res = run_compare([sc], ["carrot", "carrot+adapt"], trials=2, paths=1, model=str(small_nn), seed=2,
                      plans={sc.name: [p]}, drift="20:-0.4", adapt={"window": 30})
    rows = {r["controller"]: r for r in res.table}
    assert set(rows) == {"carrot", "carrot+adapt"} and all(r["runs"] == 2 for r in rows.values())
    assert math.isnan(rows["carrot"]["reidentifications"]) and rows["carrot+adapt"]["reidentifications"] >= 0
    for r in rows.values():
        assert 0 < r["pred_error_mm"] < 1 and 0 < r["pred_error_after_drift_mm"] < 1
    adapted = [r for r in res.runs if r["controller"] == "carrot+adapt"]
    assert all(r["adaptation"]["settings"]["window"] == 30 and r["drift"] == "20:-0.4:tendon" for r in adapted)
    md = format_markdown(res.table)
    assert "1-step error after drift (mm)" in md.splitlines()[0] and "re-ids" in md.splitlines()[0]
    with pytest.raises(InputError, match="drop \\+adapt"):
        parse_controllers("carrot,open-loop+adapt")
