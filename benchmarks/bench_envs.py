"""The Gymnasium environments: step and reset rates, and an off-the-shelf agent against random actions.

Trains stable-baselines3 agents (the `rl` extra) on a goal-reaching task and
compares their mean return and success over held-out seeds with uniformly
random actions. Default: PPO, 10,240 steps, on the cyl35_pocket scenario
(close the hand straight down into a pocket; the goal is about 135 steps
away under the right action, random actions barely move the object).

    OMP_NUM_THREADS=1 python benchmarks/bench_envs.py
    python benchmarks/bench_envs.py --algos ppo,dqn --steps 20000 --scenario cyl35_slot_left
    python benchmarks/bench_envs.py --model models/cyl35_nn.npz     # also time the model-backed env
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import gymnasium as gym
import numpy as np

import handplan.envs  # noqa: F401  (registers the environments)

from handplan.stopping import run_script

OBSERVATION = ["x", "y", "load1", "load2"]


def make(scenario: str, steps: int, env_id: str = "handplan/PlanarT42-v0", **extra):
    return gym.make(env_id, scenario=scenario, observation=extra.pop("observation", OBSERVATION),
                    max_episode_steps=steps, **extra)


def rates(env, steps: int = 3000) -> tuple[float, float]:
    """(env steps per s with random actions, resets per s)."""
    env.reset(seed=0)
    env.action_space.seed(0)
    t0, n, resets = time.perf_counter(), 0, 0
    reset_time = 0.0
    while n < steps:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        n += 1
        if terminated or truncated:
            r0 = time.perf_counter()
            env.reset()
            reset_time += time.perf_counter() - r0
            resets += 1
    r0 = time.perf_counter()
    for _ in range(10):
        env.reset()
    reset_time += time.perf_counter() - r0
    return n / (time.perf_counter() - t0 - reset_time), (resets + 10) / reset_time


def evaluate(env, policy, episodes: int, seed0: int = 1000) -> tuple[float, float, float]:
    """(mean return, success rate, mean episode length) over seeds seed0, seed0 + 1, ..."""
    returns, successes, lengths = [], 0, []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed0 + k)
        total, done, n = 0.0, False, 0
        while not done:
            obs, r, terminated, truncated, info = env.step(policy(obs))
            total += r
            n += 1
            done = terminated or truncated
        returns.append(total)
        lengths.append(n)
        successes += bool(info["is_success"])
    return float(np.mean(returns)), successes / episodes, float(np.mean(lengths))


def train(algo: str, env, steps: int, seed: int):
    import stable_baselines3 as sb3
    from stable_baselines3.common.logger import Logger

    if algo == "ppo":
        agent = sb3.PPO("MlpPolicy", env, seed=seed, n_steps=1024, batch_size=128, device="cpu", verbose=0,
                        policy_kwargs={"net_arch": [64, 64]})
    elif algo == "dqn":
        agent = sb3.DQN("MlpPolicy", env, seed=seed, device="cpu", verbose=0, learning_starts=1000,
                        exploration_fraction=0.3, target_update_interval=500, train_freq=4)
    else:
        raise SystemExit(f"unknown algorithm {algo!r}: expected ppo or dqn")
    agent.set_logger(Logger(folder=None, output_formats=[]))  # not a /tmp/SB3-<time> folder per run
    agent.learn(steps)
    return agent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="cyl35_pocket")
    ap.add_argument("--algos", default="ppo", help="comma-separated: ppo, dqn")
    ap.add_argument("--steps", type=int, default=10_240, help="training steps per agent")
    ap.add_argument("--episode-steps", type=int, default=200, help="step limit (truncation)")
    ap.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", help="a model file: also time handplan/ModelT42-v0 with it")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    env = make(args.scenario, args.episode_steps)
    step_rate, reset_rate = rates(env)
    print(f"handplan/PlanarT42-v0 ({args.scenario}): {step_rate:.0f} steps/s, {reset_rate:.0f} resets/s")
    if args.model:
        model_env = make(args.scenario, args.episode_steps, "handplan/ModelT42-v0", model=args.model,
                         observation=None)
        step_rate, reset_rate = rates(model_env)
        print(f"handplan/ModelT42-v0 ({args.model}): {step_rate:.0f} steps/s, {reset_rate:.0f} resets/s")

    print(f"\n{'policy':8s} {'train steps':>11s} {'train (s)':>10s} {'mean return':>12s} {'success':>8s} "
          f"{'episode steps':>14s}")
    rng = np.random.default_rng(args.seed)
    ret, success, length = evaluate(env, lambda obs: int(rng.integers(8)), args.episodes)
    print(f"{'random':8s} {0:11d} {0.0:10.1f} {ret:12.2f} {success:8.0%} {length:14.0f}")
    try:
        import torch
    except ImportError:
        torch = None
    if torch is not None:
        torch.set_num_threads(1)
    for algo in [a.strip() for a in args.algos.split(",") if a.strip()]:
        try:
            t0 = time.perf_counter()
            agent = train(algo, make(args.scenario, args.episode_steps), args.steps, args.seed)
        except ImportError:
            print(f"{algo:8s} skipped: stable-baselines3 is not installed (pip install 'handplan[rl]')")
            continue
        seconds = time.perf_counter() - t0
        ret, success, length = evaluate(env, lambda obs: int(agent.predict(obs, deterministic=True)[0]),
                                        args.episodes)
        print(f"{algo:8s} {args.steps:11d} {seconds:10.1f} {ret:12.2f} {success:8.0%} {length:14.0f}")


if __name__ == "__main__":
    sys.exit(run_script(main, "bench_envs"))
