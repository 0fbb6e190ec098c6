"""Benchmark of stage 4: one dreamed generation batched against one episode at a time, real episodes
in lockstep against one at a time, and one real generation with 1 and 2 worker processes and on a
2-worker local Dask cluster.

The dream: lambda x trials episodes (default 64 x 16) of up to --steps steps through an untrained
MDN-LSTM (hidden 512) and MDN-DNC (N=256, W=64, R=4, hidden 512), z = 64; the one-at-a-time
baseline dreams --alone of the episodes one by one and is scaled to the whole generation. Episodes
never die here (the done head is switched off), so both sides run every step. The MDN-DNC's batch
is also dreamed with the kernels that have no parallel build (the link's forward, the usage and
allocation) on one thread, as `dnc.fast.threads` ran them before it split them across the pool.

Real episodes: `agent.LOCKSTEP` Take Cover episodes of up to --real_steps steps with an untrained
ConvVAE (z = 64) and each Model, in lockstep (`play_episodes`) and one at a time, on one thread as
in a worker, in interleaved rounds (--rounds); the ratio is the median of the rounds' ratios.

    python bench/bench_controller.py [--lambda_ 64 --trials 16 --steps 500 --alone 8]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from worldmodels.control.dream import dream_returns  # noqa: E402
from worldmodels.control.policy import controller_shape  # noqa: E402
from worldmodels.memory.mdnrnn import MDNRNN  # noqa: E402


def dream_generation(model_type: str, population: int, trials: int, steps: int,
                     alone: int) -> tuple[float, float, float | None]:
    """Seconds of the batched generation, of the generation one episode at a time (scaled from
    `alone` episodes), and for the MDN-DNC of the batch with its kernels unsplit (`dream_unsplit`)."""
    model = untrained_model(model_type)
    with torch.no_grad():
        model.done.weight.zero_()
        model.done.bias.fill_(-20.0)  # nobody dies: every episode runs all the steps
    shape = controller_shape("DoomTakeCover", 2, None, 64, 512, 2)
    rng = np.random.default_rng(0)
    episodes = population * trials
    params, z0 = rng.standard_normal((episodes, shape.parameters)), rng.standard_normal((episodes, 64))
    rngs = [np.random.default_rng([1, b]) for b in range(episodes)]
    unsplit = None
    if model_type == "dnc":
        batched, unsplit = dream_unsplit(model, shape, params, z0, steps)
    else:
        start = time.perf_counter()
        dream_returns(model, shape, params, z0, steps, 1.15, 0.5, rngs)
        batched = time.perf_counter() - start
    start = time.perf_counter()
    for b in range(alone):
        dream_returns(model, shape, params[b:b + 1], z0[b:b + 1], steps, 1.15, 0.5, rngs[b:b + 1])
    one_by_one = (time.perf_counter() - start) / alone * episodes
    return batched, one_by_one, unsplit


def untrained_model(model_type: str) -> MDNRNN:
    torch.manual_seed(0)
    return MDNRNN(64, 2, 512, 5, model_type=model_type, predict_done=True).eval()


def dream_unsplit(model, shape, params, z0, steps) -> tuple[float, float]:
    """Seconds of the batched dream with the split kernels (today's) and with the kernels that have
    no parallel build on one thread, in alternating order, the faster of two each."""
    from dnc.fast import threads

    split = dict(threads.SPLIT_MIN_ELEMENTS)
    unsplit = {k: v for k, v in split.items() if k in threads.kernels.PARALLEL_KERNELS}  # the others serial
    times = {"split": [], "unsplit": []}
    try:
        for order in (("split", "unsplit"), ("unsplit", "split")):
            for name in order:
                threads.SPLIT_MIN_ELEMENTS = split if name == "split" else unsplit
                rngs = [np.random.default_rng([1, b]) for b in range(len(params))]
                start = time.perf_counter()
                dream_returns(model, shape, params, z0, steps, 1.15, 0.5, rngs)
                times[name].append(time.perf_counter() - start)
    finally:
        threads.SPLIT_MIN_ELEMENTS = split
    return min(times["split"]), min(times["unsplit"])


def real_episodes(model_type: str, steps: int, rounds: int) -> tuple[float, float, float]:
    """ms per episode-step alone and in lockstep, and the median of the rounds' ratios."""
    from envs import make_env
    from worldmodels.control.agent import LOCKSTEP, play_episode, play_episodes
    from worldmodels.vision.vae import ConvVAE

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    vae, model = ConvVAE(64).eval(), untrained_model(model_type)
    shape = controller_shape("DoomTakeCover", 2, None, 64, 512, 2)
    params = np.random.default_rng(0).standard_normal((LOCKSTEP, shape.parameters)).astype(np.float32) * 0.1
    envs = [make_env("DoomTakeCover", 64, steps) for _ in range(LOCKSTEP)]
    seeds = list(range(LOCKSTEP))
    alone, together = [], []
    try:
        play_episode(envs[0], vae, model, shape, params[0], 0)  # warm-up
        for r in range(rounds):
            for name in (("alone", "together") if r % 2 == 0 else ("together", "alone")):
                start = time.perf_counter()
                if name == "alone":
                    n = sum(play_episode(envs[0], vae, model, shape, params[k], k).steps for k in seeds)
                    alone.append((time.perf_counter() - start) / n)
                else:
                    n = sum(r.steps for r in play_episodes(envs, vae, model, shape, params, seeds))
                    together.append((time.perf_counter() - start) / n)
    finally:
        for env in envs:
            env.close()
        torch.set_num_threads(threads)
    ratio = float(np.median(np.array(alone) / np.array(together)))
    return 1e3 * float(np.median(alone)), 1e3 * float(np.median(together)), ratio


def real_generation(cores: int, cluster: str | None, folder: str) -> float:
    import controller

    argv = ["--tag", "smoke/DoomTakeCover", "--data_dir", folder, "--no-in_dream", "--lambda_", "8",
            "--trials", "2", "--generations", "1", "--max_episode_steps", "300", "--no_resume",
            "--experiment_name", f"bench-{cores}-{'dask' if cluster else 'processes'}",
            "--rollouts_from", "smoke-DoomTakeCover", "--vision_from", "smoke-DoomTakeCover",
            "--model_from", "smoke-DoomTakeCover", "--cores", str(cores)]
    if cluster:
        argv += ["--cluster", cluster]
    start = time.perf_counter()
    controller.main(argv)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--lambda_", type=int, default=64)
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--alone", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--real_steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--skip_dream", action="store_true")
    parser.add_argument("--skip_real", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    episodes = args.lambda_ * args.trials
    if not args.skip_dream:
        print(f"One dreamed generation: {args.lambda_} x {args.trials} = {episodes} episodes of {args.steps} steps")
        for model_type in ("lstm", "dnc"):
            batched, alone, unsplit = dream_generation(model_type, args.lambda_, args.trials, args.steps, args.alone)
            print(f"  MDN-{model_type.upper():4}  batched {batched:8.1f} s   one at a time {alone:9.0f} s (from "
                  f"{args.alone} episodes)   speed-up {alone / batched:6.1f}x (target >= 10x)")
            if unsplit is not None:
                print(f"            batched, the link's forward and the usage on one thread {unsplit:8.1f} s "
                      f"({unsplit / batched:.2f}x the split kernels' time)")
    if args.skip_real:
        return
    from worldmodels.control.agent import LOCKSTEP

    print(f"\nReal episodes (Take Cover, ConvVAE z = 64, up to {args.real_steps} steps, one thread), "
          f"ms per episode-step, median of {args.rounds} rounds:")
    for model_type in ("lstm", "dnc"):
        alone, together, ratio = real_episodes(model_type, args.real_steps, args.rounds)
        print(f"  MDN-{model_type.upper():4}  one at a time {alone:6.2f}   {LOCKSTEP} in lockstep {together:6.2f}   "
              f"speed-up {ratio:.2f}x")
    import model
    import random_rollouts
    import vision

    with tempfile.TemporaryDirectory() as folder:
        smoke = ["--tag", "smoke/DoomTakeCover", "--data_dir", folder]
        for stage in (random_rollouts, vision, model):
            stage.main(smoke)
        print("\nOne real generation (8 candidates x 2 episodes of up to 300 steps, smoke Vision and Model):")
        one = real_generation(1, None, folder)
        two = real_generation(2, None, folder)
        dask = real_generation(2, "local:2", folder)
        print(f"  1 worker process        {one:6.1f} s")
        print(f"  2 worker processes      {two:6.1f} s   ({one / two:.2f}x one)")
        print(f"  local Dask, 2 workers   {dask:6.1f} s   ({dask / two:.2f}x the processes' time, start-up included)")


if __name__ == "__main__":
    main()
