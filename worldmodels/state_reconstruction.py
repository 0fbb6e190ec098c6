"""The reconstruction test of Pommerman's Visions (thesis 4.3.1.2, 5.3; Table 5.3).

"New state frames were collected over 100 rollouts and encoded and subsequently decoded
("reconstructed"), and checked if certain parts of the reconstructed state were equal to the
original state" (5.3). Here `--games` fresh random games (100; each game is four rollouts, one per
agent's view, as in 4.3.1.1) are played as stage 1 plays them (Algorithm 1, the cap of the Vision's
rollouts), with seeds that no rollout of stage 1 uses. Every frame of every view is encoded to its
mean z, decoded and rounded back to integers, and a part of the frame counts as reconstructed when
all its values equal the original's (`worldmodels.data.state_frames.part_correct`, the comparison of
the dnc-vs-lstm test). Table 5.3's parts come first (position: both coordinates; ammo; teammate), then
the other parts that thesis 4.3.2.2 scores. Beside them, a baseline: the share of frames whose part
equals the part's most common value (a Vision that always output it would score that).

    python -m worldmodels.state_reconstruction --tag ptc/mdn-lstm --compare ptc/vision-ae/mdn-lstm

Flags: `--games N` (default 100, thesis 5.3), `--compare TAG[,TAG...]` (test these tags' Visions
on the same frames too), and the flags of vision.py that locate the Vision (`--tag`, `--data_dir`,
`--experiment_name`, `--vision_from`, `--seed`, ...).
Writes, in the first Vision's folder: `reconstruction.csv` (a row per part, a column per Vision,
the thesis's percentages beside), `reconstruction.png` (the same as a bar chart) and
`reconstruction.json` (the Visions' files, the numbers of games and frames, the seed and the shares).
`python -m worldmodels.run ptc/mdn-lstm` runs this test as its last step, after the compared tags'
Visions (`needs`), and skips it when its results are complete (`is_complete`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
from pathlib import Path

import numpy as np
import torch

from envs.pommerman import FRAME_LAYOUT
from worldmodels.core import records, seeding
from worldmodels.core.artefacts import atomic_write, read_json, write_json
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.layout import stage_dir, upstream_settings
from worldmodels.core.plots import plot_bars
from worldmodels.core.records import Inputs
from worldmodels.core.settings import VisionSettings
from worldmodels.data.rollouts import play_random_game
from worldmodels.data.state_frames import PARTS as SCORED_PARTS
from worldmodels.data.state_frames import part_correct
from worldmodels.vision.files import VISION_FILE, encode_frames, load_vision

TABLE_5_3 = {"position": {"vae": 0.47, "ae": 0.62}, "ammo": {"vae": 0.52, "ae": 0.64},
             "teammate": {"vae": 0.82, "ae": 0.75}}  # the thesis's shares, VAE and AE
PARTS = (*TABLE_5_3, *(part for part in SCORED_PARTS if part not in TABLE_5_3))  # Table 5.3's, then 4.3.2.2's
RESULTS_CSV, RESULTS_PNG, RESULTS_JSON = "reconstruction.csv", "reconstruction.png", "reconstruction.json"
BASELINE = "most common value"  # the column of the trivial reconstruction: every frame's part its most common value


def fresh_states(seed: int, games: int, rollouts: dict) -> np.ndarray:
    """Every frame of the four views of `games` new random games, played with the policy and cap of the
    rollouts whose settings are `rollouts`: (N, 375) uint8."""
    fresh = seeding.int_seed(seed, seeding.RECONSTRUCTION_GAMES)  # stage 1 derives its games from `seed` itself
    return np.concatenate([view["states"] for game in range(games) for view in play_random_game(
        game, fresh, rollouts["max_episode_steps"], rollouts["repeat_probability"],
        rollouts["balance_no_actions"], rollouts["force_actions"])])


@torch.no_grad()
def reconstruct(vision, states: np.ndarray, batch_size: int = 1024) -> np.ndarray:
    """Encode frames (N, 375) to their mean z, decode and round: reconstructed frames (N, 375) uint8."""
    mu, _ = encode_frames(vision, states, batch_size)
    return np.concatenate([vision.tensor_to_frames(vision.decode(torch.from_numpy(mu[i:i + batch_size])))
                           for i in range(0, len(mu), batch_size)])


def shares(original: np.ndarray, reconstructed: np.ndarray) -> dict[str, float]:
    """The share of frames (N, 375) whose part is reconstructed exactly, per part in the order of PARTS."""
    correct = part_correct(np.asarray(reconstructed, np.int64), np.asarray(original, np.int64)).mean(0)  # (P,)
    return {part: float(correct[list(SCORED_PARTS).index(part)]) for part in PARTS}


def most_common(states: np.ndarray) -> np.ndarray:
    """The baseline reconstruction: every frame (N, 375) with each field set to its most common value."""
    baseline = np.array(states, np.int64)
    for sl in FRAME_LAYOUT.values():
        values, counts = np.unique(baseline[:, sl], axis=0, return_counts=True)
        baseline[:, sl] = values[counts.argmax()]
    return baseline


def load_pommerman_vision(settings):
    """The dense Vision of `settings` and a label for it, e.g. 'vae (ptc-mdn-lstm)'."""
    path = stage_dir(settings, "vision") / VISION_FILE
    vision, trained = load_vision(path)
    if trained.get("game") != "PommeTeamCompetition" or trained["vision_type"] not in ("vae", "ae"):
        raise UserError(f"{path}: a {trained['vision_type']} Vision of {trained.get('game')}; the reconstruction "
                        "test is for Pommerman's dense VAE and AE (--vision_type vae or ae)")
    return vision, f"{trained['vision_type']} ({path.parent.parent.name})", trained["vision_type"]


def write_results(folder: Path, results: dict[str, dict[str, float]], types: dict[str, str], frames: int,
                  games: int) -> None:
    """`reconstruction.csv` (a row per part, a column per Vision and the thesis's) and its bar chart."""
    thesis = {f"thesis {kind}": {part: TABLE_5_3.get(part, {}).get(kind) for part in PARTS} for kind in ("vae", "ae")}
    columns = {**results, **thesis}
    with atomic_write(folder / RESULTS_CSV) as temporary, open(temporary, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["part", *columns])
        for part in PARTS:
            writer.writerow([part, *("" if c[part] is None else f"{c[part]:.4f}" for c in columns.values())])
    series = {label: [values[part] for part in PARTS] for label, values in results.items()}
    for kind in dict.fromkeys(types.values()):  # the thesis's bars for the kinds compared
        series[f"thesis {kind} (Table 5.3)"] = [TABLE_5_3.get(part, {}).get(kind) for part in PARTS]
    plot_bars([SCORED_PARTS[part] for part in PARTS], series, folder / RESULTS_PNG,
              ylabel="frames reconstructed exactly",
              title=f"Reconstruction of {frames:,} frames of {games} fresh random games (thesis Table 5.3)")


def print_table(results: dict[str, dict[str, float]], frames: int, games: int) -> None:
    """The table of thesis Table 5.3, with the thesis's percentages beside."""
    labels = [*results, "thesis vae", "thesis ae"]
    print(f"Share of {frames:,} frames of {games} fresh random games whose part is reconstructed exactly "
          "(thesis 5.3, Table 5.3):")
    print(f"{'part':<24}" + "".join(f"{label:>{len(label) + 3}}" for label in labels))
    for i, part in enumerate(PARTS):
        if i == len(TABLE_5_3):
            print("also scored in thesis 4.3.2.2:")
        thesis = [TABLE_5_3.get(part, {}).get(kind) for kind in ("vae", "ae")]
        cells = [f"{results[label][part]:.1%}" for label in results] + [f"{t:.0%}" if t else "" for t in thesis]
        print(f"{SCORED_PARTS[part]:<24}"
              + "".join(f"{cell:>{len(label) + 3}}" for cell, label in zip(cells, labels, strict=True)))


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list]:
    """This test's own flags (--games, --compare), and the settings of vision.py that locate each Vision:
    the first from the other flags, then one per --compare tag."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--games", type=int, default=100)
    parser.add_argument("--compare", default="")
    own, rest = parser.parse_known_args(argv)
    if own.games < 1:
        raise UserError(f"--games: expected a value >= 1, got {own.games}")
    settings = resolve("vision", rest, __doc__)
    own.compare = [tag for tag in own.compare.split(",") if tag]
    return own, [settings] + [resolve("vision", ["--tag", tag, "--data_dir", settings.data_dir]) for tag in own.compare]


# ---------------------------------------------------------------------- for `python -m worldmodels.run`

FLAGS = {f.name for f in dataclasses.fields(VisionSettings)} | {"games", "compare"}  # the flags this test takes


def needs(argv: list[str]) -> list[tuple[str, str]]:
    """The other tags' stages this test reads, as (tag, stage): the Vision of each --compare tag."""
    return [(tag, "vision") for tag in parse(argv)[0].compare]


def vision_inputs(compared) -> dict[str, Inputs]:
    """The Visions the test reads, in order (`worldmodels.core.records`)."""
    return {f"Vision {i + 1} ({settings.tag or settings.experiment_name})":
            Inputs(stage_dir(settings, "vision"), (VISION_FILE,)) for i, settings in enumerate(compared)}


def is_complete(argv: list[str]) -> bool:
    """Whether the results on disk are for these games and seed and these Visions as they are now (by
    their digests): a Vision trained further or again makes the test run again."""
    own, compared = parse(argv)
    path = stage_dir(compared[0], "vision") / RESULTS_JSON
    if not path.exists():
        return False
    recorded = read_json(path)
    try:
        inputs = records.digest_inputs(vision_inputs(compared))
    except UserError:
        return False
    return (isinstance(recorded, dict)
            and (recorded.get("games"), recorded.get("seed")) == (own.games, compared[0].seed)
            and recorded.get("inputs", {}).keys() == inputs.keys()
            and not records.changed_inputs(recorded["inputs"], inputs))


def print_saved(argv: list[str]) -> None:
    """The table of the results on disk (a complete test is not run again)."""
    recorded = read_json(stage_dir(parse(argv)[1][0], "vision") / RESULTS_JSON)
    print_table({label: recorded["shares"][label] for label in recorded["columns"]}, recorded["frames"],
                recorded["games"])


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    # 1. Settings: this test's own flags, then vision.py's, which locate the Vision(s).
    own, compared = parse(argv)
    settings = compared[0]
    visions = [load_pommerman_vision(s) for s in compared]
    inputs = records.digest_inputs(vision_inputs(compared))  # what the results are of

    # 2. Fresh random games, played like the rollouts the first Vision was trained on (thesis 5.3).
    rollouts = upstream_settings(stage_dir(settings, "random_rollouts"), "random_rollouts")
    states = fresh_states(settings.seed, own.games, rollouts)

    # 3. Encode, decode, round and compare, part by part (Table 5.3).
    results = {label: shares(states, reconstruct(vision, states)) for vision, label, _ in visions}
    results[BASELINE] = shares(states, most_common(states))
    print_table(results, len(states), own.games)
    folder = stage_dir(settings, "vision")
    write_results(folder, results, {label: kind for _, label, kind in visions}, len(states), own.games)
    write_json(folder / RESULTS_JSON, {"visions": [str(stage_dir(s, "vision") / VISION_FILE) for s in compared],
                                       "games": own.games, "frames": len(states), "seed": settings.seed,
                                       "inputs": inputs,
                                       "columns": list(results), "shares": results})  # (JSON sorts keys)
    print(f"written: {folder / RESULTS_CSV}, {folder / RESULTS_PNG}, {folder / RESULTS_JSON}")
    return results


if __name__ == "__main__":
    report_errors(main)()
