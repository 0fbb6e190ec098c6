"""Benchmark of stage 1: collection throughput against the bare environment, in one process.

Prints frames/s of (a) the bare env (`make_env`, 64x64 frames, Algorithm 1 actions, nothing kept),
(b) random_rollouts.py with 1 worker and (c) with 2 workers, and the ratios: the stage's overhead
over bare stepping (target under 25%) and the 2-worker speed-up (target at least 1.7x). For
CarRacing also Gymnasium's own `CarRacing-v3`, bare, against the project's (`envs.car_racing`,
which draws the same frames faster).

    python bench/bench_rollouts.py --game DoomTakeCover --rollouts 40 --repeats 3
    python bench/bench_rollouts.py --game CarRacing --rollouts 2 --max_episode_steps 300
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import random_rollouts  # noqa: E402
from envs import game_spec, make_env  # noqa: E402
from worldmodels.data.random_policy import RandomPolicy  # noqa: E402
from worldmodels.data.rollouts import rollout_seeds  # noqa: E402


def gymnasium_car_racing(max_steps: int | None):
    """Gymnasium's own CarRacing-v3, resized as `make_env` resizes."""
    import gymnasium as gym

    from envs.wrappers import ResizeFrame

    steps = max_steps or game_spec("CarRacing").max_episode_steps
    return ResizeFrame(gym.make("CarRacing-v3", max_episode_steps=steps))


def bare_env(game: str, frames: int, max_steps: int | None, gymnasium: bool = False) -> float:
    """Frames/s of the env alone, with the rollouts' policy and episode cap (`gymnasium`: Gymnasium's
    own CarRacing)."""
    spec = game_spec(game)
    env = gymnasium_car_racing(max_steps) if gymnasium else make_env(game, 64, max_steps)
    count, rollout_id = 0, 0
    start = time.perf_counter()
    while count < frames:
        env_seed, rng = rollout_seeds(0, rollout_id)
        policy = RandomPolicy(spec.action_low, spec.action_high, rng, spec.balance_no_actions,
                              spec.force_actions)
        env.reset(seed=env_seed)
        count += 1
        while True:
            _, _, terminated, truncated, _ = env.step(policy())
            count += 1
            if terminated or truncated:
                break
        rollout_id += 1
    seconds = time.perf_counter() - start
    env.close()
    return count / seconds


def stage(game: str, rollouts: int, cores: int, max_steps: int | None) -> tuple[float, float]:
    """Frames/s of random_rollouts.py: (including process start-up, excluding it)."""
    with tempfile.TemporaryDirectory() as folder:
        argv = ["--game", game, "--data_dir", folder, "--num_rollouts", str(rollouts),
                "--cores", str(cores)]
        if max_steps:
            argv += ["--max_episode_steps", str(max_steps)]
        start = time.perf_counter()
        summary = random_rollouts.main(argv)
        seconds = time.perf_counter() - start
    return summary.frames / seconds, summary.frames_per_second


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--game", default="DoomTakeCover")
    parser.add_argument("--rollouts", type=int, default=40)
    parser.add_argument("--max_episode_steps", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    # This machine's speed drifts (a shared VM): interleave the three measurements and keep the best
    # of --repeats rounds of each.
    bare, one, two, one_total, two_total, theirs = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    car = game_spec(args.game).name == "CarRacing"
    for _ in range(args.repeats):
        total, rate = stage(args.game, args.rollouts, 1, args.max_episode_steps)
        one, one_total = max(one, rate), max(one_total, total)
        bare = max(bare, bare_env(args.game, int(total * 4), args.max_episode_steps))
        if car:
            theirs = max(theirs, bare_env(args.game, int(total * 4), args.max_episode_steps, gymnasium=True))
        total, rate = stage(args.game, 2 * args.rollouts, 2, args.max_episode_steps)
        two, two_total = max(two, rate), max(two_total, total)
    print(f"\n{args.game}: frames/s")
    print(f"  bare env (1 process)         {bare:8.0f}")
    if car:
        print(f"  Gymnasium's CarRacing-v3     {theirs:8.0f}   (the project's draws the same frames "
              f"{bare / theirs:.2f}x as fast)")
    print(f"  random_rollouts.py, 1 worker {one:8.0f}   ({one_total:.0f} with start-up)")
    print(f"  random_rollouts.py, 2 workers{two:8.0f}   ({two_total:.0f} with start-up)")
    print(f"  overhead of the stage over the bare env: {bare / one - 1:6.1%}   (target < 25%)")
    print(f"  2 workers / 1 worker:                    {two / one:6.2f}x  (target >= 1.7x)")


if __name__ == "__main__":
    main()
