"""Multi-step fine-tuning: training windows, and rollouts that improve on held-out episodes."""

import numpy as np
import pytest

from handplan.data.dataset import Dataset
from handplan.data.transitions import Episode
from handplan.dynamics.multistep import multistep_finetune, window_starts
from handplan.dynamics.training import applied_choices, train_model
from handplan.errors import InputError
from handplan.layout import COLUMN_INDEX

C = COLUMN_INDEX


def test_window_starts_stay_inside_one_episode_and_skip_unusable_rows():
    episode = np.r_[np.zeros(10, int), np.ones(6, int)]
    usable = np.ones(16, bool)
    usable[3] = False
    # episode 0: rows 4..9 usable in a row -> windows of 4 start at 4, 5, 6; row 0..2 too short
    # episode 1: rows 10..15 -> starts 10, 11, 12; every 2nd of each run
    np.testing.assert_array_equal(window_starts(episode, usable, 4, 1), [4, 5, 6, 10, 11, 12])
    np.testing.assert_array_equal(window_starts(episode, usable, 4, 2), [4, 6, 10, 12])
    assert window_starts(episode, usable, 17, 1).size == 0


def _episodes(n: int, steps: int, seed: int) -> list[Episode]:
    """A hand-like toy: actions held for a while move the object, loads follow the action with a lag."""
    rng = np.random.default_rng(seed)
    out = []
    for e in range(n):
        s = np.zeros((steps + 1, 13))
        s[0, C["x"]], s[0, C["y"]] = rng.uniform(-5, 5, 2)
        acts = np.repeat(rng.choice([-1.0, 0.0, 1.0], size=(steps // 10 + 1, 2)), 10, axis=0)[:steps]
        for t in range(steps):
            x, y, l1, l2 = s[t, [C["x"], C["y"], C["load1"], C["load2"]]]
            s[t + 1, C["load1"]] = 0.8 * l1 + 2.0 * acts[t, 0]
            s[t + 1, C["load2"]] = 0.8 * l2 + 2.0 * acts[t, 1]
            s[t + 1, C["x"]] = x + 0.02 * (l1 - l2) - 0.01 * x
            s[t + 1, C["y"]] = y + 0.02 * (l1 + l2) - 0.01 * y
        out.append(Episode(s[:-1], acts, s[1:], None, episode_number=e, failed=False))
    return out


def _rollout_error(model, episodes, h: int) -> float:
    errs = []
    for e in episodes:
        for t in range(0, len(e.actions) - h, 20):
            roll = model.rollout(e.states[t], e.actions[t:t + h])
            errs.append(np.sqrt(np.mean(np.sum((roll[1:, :2] - e.next_states[t:t + h, :2]) ** 2, axis=1))))
    return float(np.median(errs))


def test_finetuning_on_rollouts_lowers_the_rollout_error_of_an_underfitted_model():
    data = Dataset.from_episodes(_episodes(30, 200, seed=0), {"object": "cyl35"})
    held_out = _episodes(3, 200, seed=1)
    opts = dict(features=["x", "y", "load1", "load2"], context=False, smooth=0, mirror=False, seed=0,
                hidden=(16, 16), ensemble=2, epochs=30)
    one_step = train_model("nn", data, multistep=0, **opts)
    tuned = train_model("nn", data, multistep=15, **opts)
    facts = tuned.info["multistep"]
    assert facts["horizon"] == 15 and facts["windows"] > 20
    assert facts["val_loss_after"] < facts["val_loss_before"]
    # the same one-step fit (same seed) before the fine-tuning; the rollouts of 30 steps on new episodes
    assert _rollout_error(tuned, held_out, 30) < _rollout_error(one_step, held_out, 30)
    assert "multistep" not in one_step.info
    assert applied_choices(tuned)["multistep"] == 15 and applied_choices(one_step)["multistep"] == 0


def test_multistep_is_refused_for_other_kinds_and_out_of_range():
    data = Dataset.from_episodes(_episodes(2, 40, seed=3), {"object": "cyl35"})
    with pytest.raises(InputError, match="multistep.*nn"):
        train_model("knn", data, multistep=10, smooth=0, mirror=False)
    with pytest.raises(InputError, match="multistep.*0 \\(none\\) to"):
        train_model("nn", data, multistep=-1, smooth=0, mirror=False)


def test_too_few_windows_leave_the_model_unchanged():
    data = Dataset.from_episodes(_episodes(2, 12, seed=2), {"object": "cyl35"})
    opts = dict(features=["x", "y", "load1", "load2"], context=False, smooth=0, mirror=False, seed=0,
                hidden=(8,), ensemble=1, epochs=2)
    before = train_model("nn", data, multistep=0, **opts)
    after = multistep_finetune(train_model("nn", data, multistep=0, **opts), data, horizon=10)
    assert after.info["multistep"]["skipped"] == "too few windows"
    np.testing.assert_array_equal(before.predict(data.states[:5], data.actions[:5]),
                                  after.predict(data.states[:5], data.actions[:5]))


def test_train_command_fine_tunes_on_request_and_says_so(rum_dir, tmp_path, capsys):
    import json

    from handplan.cli import main

    f = str(rum_dir / "testpaths_cyl35_d_v0.pkl")
    out = tmp_path / "m.npz"
    common = ["train", "nn", "--data", f, "--holdout-paths", "1,2,3,4,5", "--epochs", "2", "--hidden", "8",
              "--ensemble", "1", "--out", str(out), "--json"]
    assert main([*common, "--multistep", "10"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["multistep"]["horizon"] == 10 and summary["multistep"]["windows"] > 20
    assert main([*common, "--multistep", "-3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--multistep" in err[0]
