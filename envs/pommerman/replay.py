"""Replaying the recorded games of the original (``tests/data/pommerman/``, format in ``tests/data/README.md``).

``first_difference(trace)`` replays one trace through the engine (and its SimpleAgents) and
names the first thing that differs, by trace seed, step and field; ``None`` means it replays
exactly. ``python -m envs.pommerman check PATH`` runs it over a whole file.
"""

from __future__ import annotations

import gzip
import json
import random
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

from .engine import Game, canonical_observation, observation_sha
from .simple_agent import SimpleAgent


def load_traces(path: str | Path) -> Iterator[dict]:
    """The traces of a ``.jsonl.gz`` file, one dict per line."""
    with gzip.open(path, "rt") as f:
        for line in f:
            if line.strip():
                yield json.loads(line)


@lru_cache(maxsize=2)
def read_traces(path: str | Path) -> tuple[dict, ...]:
    """All traces of a file, parsed once per process (the tests share them)."""
    return tuple(load_traces(path))


def _first_key_difference(ours: dict, theirs: dict) -> str:
    for key in sorted(set(ours) | set(theirs)):
        if ours.get(key) != theirs.get(key):
            return f"{key}: ours {ours.get(key)!r}, recorded {theirs.get(key)!r}"
    return "?"


def first_difference(trace: dict, check_agents: bool = True) -> str | None:
    """The first difference between the engine and a recorded trace, or ``None``.

    Checked per step, in this order: SimpleAgent actions (if ``check_agents``), state, the four
    observations (full where recorded, else their hashes), rewards, done and result.
    """
    seed = trace["meta"].get("seed")
    where = lambda step: f"trace seed {seed}, step {step}"  # noqa: E731
    game = Game(max_steps=trace["meta"].get("max_steps", 800),
                max_blast_strength=trace["meta"].get("max_blast_strength", 4))
    game.set_state(trace["init"])
    if game.get_state() != trace["init"]:
        return f"{where(0)}: state does not round-trip: " \
               f"{_first_key_difference(game.get_state(), trace['init'])}"
    agents = {i: SimpleAgent(random.Random(p["rng_seed"]))
              for i, p in enumerate(trace["meta"]["policies"]) if p["type"] == "simple"}
    observations = game.observations()
    expected_obs, expected_sha = trace.get("init_obs"), trace["init_obs_sha"]
    for t, step in enumerate([None] + trace["steps"]):
        if step is not None:
            if check_agents:
                for i, agent in agents.items():
                    if 10 + i in observations[i]["alive"]:
                        action = agent.act(observations[i])
                        if action != step["actions"][i]:
                            return f"{where(t)}: SimpleAgent {i} acts {action}, " \
                                   f"recorded {step['actions'][i]}"
            game.step(step["actions"])
            state = game.get_state()
            if state != step["state"]:
                return f"{where(t)}: state.{_first_key_difference(state, step['state'])}"
            observations = game.observations()
            expected_obs, expected_sha = step.get("obs"), step["obs_sha"]
        for i, obs in enumerate(observations):
            if expected_obs is not None:
                ours = canonical_observation(obs)
                if ours != expected_obs[i]:
                    return f"{where(t)}: obs[{i}].{_first_key_difference(ours, expected_obs[i])}"
            if observation_sha(obs) != expected_sha[i]:
                return f"{where(t)}: obs_sha[{i}] {observation_sha(obs)} != {expected_sha[i]}"
        if step is None:
            continue
        if game.rewards() != step["rewards"]:
            return f"{where(t)}: rewards {game.rewards()} != {step['rewards']}"
        if game.done() != step["done"]:
            return f"{where(t)}: done {game.done()} != {step['done']}"
        info = game.info()
        if info["result"].name != step["result"] or info.get("winners", []) != step["winners"]:
            return f"{where(t)}: result {info} != {step['result']} {step['winners']}"
    return None
