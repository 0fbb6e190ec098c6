"""The dnc-vs-lstm test (thesis 4.3.2.2, 5.3.2, Figure 5.4): which no-vision Model predicts the next
Pommerman state better, the LSTM (Table 4.11) or the DNC (Table 4.13)?

Reads   DATA_DIR/PommeTeamCompetition/EXPERIMENT/model/model.npz of the LSTM and of the DNC Model
Writes  DATA_DIR/PommeTeamCompetition/EXPERIMENT/test/ (EXPERIMENT: the --tag's, --experiment_name)
          dnc_vs_lstm.csv   a row per part: the share of predictions right for the LSTM, the DNC and a
                            uniform random guess (whole parts, then single values)
          dnc_vs_lstm.png   Figure 5.4: grouped bars of the whole-part shares
          dnc_vs_lstm.json  the settings, the Models and the counts behind the shares

`--rollouts` fresh random games (1,000 in the thesis) are played as the Models' training rollouts
were (Algorithm 1, four rollouts per game, one per agent's view) with seeds no training rollout
uses. Along each rollout both Models get the real [s_t, a_t] (their state carried from step to
step) and their prediction of s_{t+1} is decoded (unscaled, rounded to a possible value) and compared with
the real s_{t+1}, part by part (`worldmodels.data.state_frames`): position, position matches board,
ammo, blast strength, can kick, teammate, enemies, bomb blast, bomb life, alive. The random column
is the exact expected share of a guess drawing every integer uniformly from its possible values.

    python -m worldmodels.dnc_vs_lstm --tag ptc/no-vision/model-dnc
    python -m worldmodels.dnc_vs_lstm --tag ptc-quick/no-vision/model-dnc --cores 2
    python -m worldmodels.dnc_vs_lstm --lstm_from my-lstm --dnc_from my-dnc --rollouts 50

With `--tag` of a `.../model-dnc` or `.../model-lstm` tag the other Model is its twin tag's.
`python -m worldmodels.run` runs this test as the last step of those tags, after their rollouts,
their Model and the twin's Model (`needs`), and skips it when its results are complete (`is_complete`).
"""

from __future__ import annotations

import csv
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs import canonical_game
from envs.pommerman.constants import NUM_ACTIONS
from worldmodels.core import records, seeding, tags
from worldmodels.core.artefacts import atomic_write, read_json, write_json
from worldmodels.core.devices import set_threads, torch_device
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.executors import make_executor, resolve_cores
from worldmodels.core.layout import experiment_dir
from worldmodels.core.plots import plot_bars
from worldmodels.core.records import Inputs
from worldmodels.core.settings import build_parser, identity, setting, validate
from worldmodels.data.episodes import Episode, episode_batch, one_hot_actions
from worldmodels.data.rollouts import play_random_game
from worldmodels.data.state_frames import PARTS, decode, part_correct, random_expectation, value_share
from worldmodels.memory.mdnrnn import MODEL_FILE, load_model

GAME = "PommeTeamCompetition"
KINDS = ("lstm", "dnc")
RESULTS = "dnc_vs_lstm"


@dataclass
class DncVsLstmSettings:
    """The flags of the dnc-vs-lstm test (thesis 4.3.2.2)."""

    tag: str | None = setting(None, "the tag of either no-vision Model (e.g. ptc/no-vision/model-dnc); "
                              "its [test] section and twin tag fill in the rest", identity=False)
    data_dir: str = setting("data", "root of all artefacts", "thesis 3.1 (--data_dir)", identity=False)
    game: str = setting(GAME, "the game (only PommeTeamCompetition has raw-frame Models)", "thesis 4.3.2")
    experiment_name: str | None = setting(None, "the folder whose test/ receives the results (default: the "
                                          "tag with '/' as '-')", "thesis 3.1", identity=False)
    lstm_from: str | None = setting(None, "the experiment whose model/ holds the LSTM Model (default: the "
                                    "tag's, or its model-lstm twin's)", identity=False)
    dnc_from: str | None = setting(None, "the experiment whose model/ holds the DNC Model (default: the "
                                   "tag's, or its model-dnc twin's)", identity=False)
    rollouts: int = setting(1000, "fresh random games to test on (each gives four rollouts)",
                            "thesis 4.3.2.2", minimum=1)
    max_episode_steps: int | None = setting(None, "cap on a game's steps (default: the training rollouts')",
                                            minimum=1)
    seed: int = setting(0, "the fresh games derive from this seed", minimum=0)
    batch_size: int = setting(64, "rollouts per batch through the Models", identity=False, minimum=1)
    cores: int = setting(0, "worker processes for the games and threads for the Models (0 = all cores)",
                         "thesis 3.1.1 (--cores)", identity=False, minimum=0)
    gpu: bool = setting(False, "use CUDA when available", "thesis 3.1 (--gpu)", identity=False)


def resolve_settings(argv: list[str] | None) -> DncVsLstmSettings:
    """Defaults < the tag's [common] and [test] values this test knows < explicit flags."""
    explicit = vars(build_parser(DncVsLstmSettings, __doc__).parse_args(argv))
    known = {f.name for f in dataclasses.fields(DncVsLstmSettings)}
    values = {}
    if explicit.get("tag"):
        values = {k: v for k, v in tags.preset(explicit["tag"], "test").items() if k in known}
    settings = DncVsLstmSettings(**(values | explicit))
    settings.game = canonical_game(settings.game)
    if settings.game != GAME:
        raise UserError(f"--game {settings.game}: the dnc-vs-lstm test is Pommerman's (thesis 4.3.2.2); its "
                        f"Models read raw {GAME} frames")
    if settings.experiment_name is None:
        settings.experiment_name = settings.tag.replace("/", "-") if settings.tag else "dnc-vs-lstm"
    validate(settings)
    return settings


def own_kind(tag: str) -> str:
    """The kind of Model a tag's [model] trains."""
    return tags.preset(tag, "model").get("model_type", "lstm")


def twin_tag(tag: str) -> str | None:
    """The tag of the other kind's Model (model-lstm <-> model-dnc), if there is one."""
    own = own_kind(tag)
    twin = tag[:-len(own)] + ("dnc" if own == "lstm" else "lstm") if tag.endswith(f"model-{own}") else None
    return twin if twin in tags.names() else None


def model_experiments(settings: DncVsLstmSettings) -> dict[str, str]:
    """The experiment of each Model: --lstm_from / --dnc_from, else the tag's own experiment for the
    kind its [model] trains and the twin tag's (model-lstm <-> model-dnc) for the other."""
    found = {"lstm": settings.lstm_from, "dnc": settings.dnc_from}
    if settings.tag:
        own = own_kind(settings.tag)
        other = "dnc" if own == "lstm" else "lstm"
        found[own] = found[own] or settings.experiment_name
        twin = twin_tag(settings.tag)
        if found[other] is None and twin:
            found[other] = twin.replace("/", "-")
    for kind in KINDS:
        if found[kind] is None:
            raise UserError(f"--{kind}_from: name the experiment of the {kind.upper()} Model (or give --tag of "
                            "a .../model-lstm or .../model-dnc tag)")
    return found


def model_paths(settings: DncVsLstmSettings) -> dict[str, Path]:
    """The file of each kind's Model."""
    return {kind: experiment_dir(settings, name) / "model" / MODEL_FILE
            for kind, name in model_experiments(settings).items()}


def load_models(paths: dict[str, Path], device) -> dict[str, tuple]:
    """Each kind's (Model, its settings, its file), checked to be a no-vision Model of that kind."""
    models = {}
    for kind, path in paths.items():
        if not path.exists():
            raise UserError(f"{path}: no Model here; train it first (python model.py --tag ...), or set "
                            f"--{kind}_from")
        model, trained = load_model(path, device)
        if trained.get("model_input") != "frames" or trained["model_type"] != kind:
            raise UserError(f"{path}: a {trained['model_type']} Model on {trained.get('model_input', 'latents')}; "
                            f"--{kind}_from needs a no-vision {kind} Model (--model_input frames)")
        models[kind] = (model, trained, path)
    return models


def rollout_policy(settings: DncVsLstmSettings, trained: dict) -> dict:
    """Algorithm 1's settings and the cap of the rollouts the Model was trained on (their settings.json),
    so the fresh games are played the same way; the defaults where that folder is gone."""
    name = trained.get("rollouts_from") or trained["experiment_name"]
    recorded = experiment_dir(settings, name) / "random_rollouts" / "settings.json"
    policy = {"max_episode_steps": 800, "repeat_probability": 0.9, "balance_no_actions": False,
              "force_actions": False}
    if recorded.exists():
        policy |= {k: v for k, v in read_json(recorded).items() if k in policy and v is not None}
    else:
        print(f"note: {recorded} not found; the games use Algorithm 1's defaults")
    if settings.max_episode_steps is not None:
        policy["max_episode_steps"] = settings.max_episode_steps
    return policy


def play_game(job: tuple[int, int, dict]) -> list[dict[str, np.ndarray]]:
    """Task: fresh game `game_id` as four rollouts (one per agent's view)."""
    game_id, seed, policy = job
    return play_random_game(game_id, seed, policy["max_episode_steps"], policy["repeat_probability"],
                            policy["balance_no_actions"], policy["force_actions"])


def as_episode(index: int, rollout: dict) -> Episode:
    return Episode(index, None, None, one_hot_actions(rollout["actions"], NUM_ACTIONS), rollout["terminated"],
                   states=rollout["states"])


@torch.no_grad()
def predictions(model, episodes: list[Episode], batch_size: int, device) -> list[np.ndarray]:
    """Each rollout's decoded predictions (T, 375) of s_1..s_T given the real [s_t, a_t] (teacher forcing).

    Rollouts go through in batches of similar length (each row keeps its own state, so the batch
    changes nothing but the padding).
    """
    order = sorted(range(len(episodes)), key=lambda i: len(episodes[i].actions))
    out: list[np.ndarray] = [np.empty(0)] * len(episodes)
    for start in range(0, len(order), batch_size):
        rows = order[start:start + batch_size]
        batch = episode_batch([episodes[i] for i in rows], None)
        prediction, _ = model(torch.as_tensor(batch.z[:-1], device=device),  # (T, B, 375) scaled s_t
                              torch.as_tensor(batch.actions, device=device))  # (T, B, 6) one-hot a_t
        decoded = decode(prediction.mean.cpu().numpy())  # (T, B, 375) integer s_{t+1}
        for b, i in enumerate(rows):
            out[i] = decoded[:len(episodes[i].actions), b]
    return out


def score(predicted: list[np.ndarray], episodes: list[Episode]) -> tuple[np.ndarray, np.ndarray]:
    """The shares (P,) of whole parts and of single values predicted right, over every transition."""
    real = np.concatenate([e.states[1:] for e in episodes]).astype(np.int64)  # (N, 375)
    guess = np.concatenate(predicted)
    return part_correct(guess, real).mean(0), value_share(guess, real).mean(0)


def write_results(folder: Path, results: dict[str, tuple[np.ndarray, np.ndarray]], summary: dict) -> None:
    """The CSV (a row per part), Figure 5.4's bars and the JSON summary."""
    columns = list(results)
    with atomic_write(folder / f"{RESULTS}.csv") as temporary, open(temporary, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["part", "label", *columns, *(f"{c}_values" for c in columns)])
        for p, (part, label) in enumerate(PARTS.items()):
            writer.writerow([part, label, *(f"{results[c][0][p]:.6f}" for c in columns),
                             *(f"{results[c][1][p]:.6f}" for c in columns)])
    series = {c.upper() if c in KINDS else c.capitalize(): [float(v) for v in results[c][0]] for c in columns}
    plot_bars(list(PARTS.values()), series, folder / f"{RESULTS}.png", ylabel="predicted states with the part right",
              title=f"[ptc / no-vision / dnc-vs-lstm-test]: {summary['transitions']:,} predictions over "
                    f"{summary['games']:,} fresh games (thesis Figure 5.4)")
    write_json(folder / f"{RESULTS}.json", summary)


def print_table(results: dict[str, tuple[np.ndarray, np.ndarray]], transitions: int, games: int) -> None:
    print(f"Share of {transitions:,} predicted next states of {games:,} fresh random games with the part "
          "right (thesis 4.3.2.2, Figure 5.4); in brackets the share of its single values:")
    print(f"{'part':<24}" + "".join(f"{c.upper():>19}" for c in results))
    for p, label in enumerate(PARTS.values()):
        print(f"{label:<24}" + "".join(f"{results[c][0][p]:>10.1%} ({results[c][1][p]:>6.1%})" for c in results))


# ---------------------------------------------------------------------- for `python -m worldmodels.run`

FLAGS = {f.name for f in dataclasses.fields(DncVsLstmSettings)}  # the run-time flags this test takes


def needs(argv: list[str]) -> list[tuple[str, str]]:
    """The other tags' stages this test reads, as (tag, stage): the twin tag's Model, unless
    --lstm_from / --dnc_from names where that Model is."""
    settings = resolve_settings(argv)
    twin = twin_tag(settings.tag) if settings.tag else None
    if twin is None or getattr(settings, f"{own_kind(twin)}_from"):
        return []
    return [(twin, "model")]


def results_path(settings: DncVsLstmSettings) -> Path:
    return experiment_dir(settings) / "test" / f"{RESULTS}.json"


def model_inputs(settings: DncVsLstmSettings) -> dict[str, Inputs]:
    """The two Models the test reads (`worldmodels.core.records`)."""
    return {f"the {kind.upper()} Model": Inputs(path.parent, (path.name,))
            for kind, path in model_paths(settings).items()}


def is_complete(argv: list[str]) -> bool:
    """Whether the results on disk are for these settings and these Models as they are now (by their
    digests): a Model trained further or again makes the test run again."""
    settings = resolve_settings(argv)
    path = results_path(settings)
    if not path.exists():
        return False
    summary = read_json(path)
    try:
        inputs = records.digest_inputs(model_inputs(settings))
    except UserError:
        return False
    return (isinstance(summary, dict) and isinstance(summary.get("settings"), dict)
            and all(summary["settings"].get(key) == value for key, value in identity(settings).items())
            and not records.changed_inputs(summary.get("inputs", {}), inputs))


def print_saved(argv: list[str]) -> None:
    """The table of the results on disk (a complete test is not run again)."""
    summary = read_json(results_path(resolve_settings(argv)))
    results = {c: (np.array([summary["shares"][c][part] for part in PARTS]),
                   np.array([summary["value_shares"][c][part] for part in PARTS])) for c in (*KINDS, "random")}
    print_table(results, summary["transitions"], summary["games"])


def main(argv: list[str] | None = None) -> Path:
    # 1. Settings; the two Models and how their training rollouts were played.
    settings = resolve_settings(argv)
    device = torch_device(settings.gpu)
    set_threads(resolve_cores(settings.cores))
    models = load_models(model_paths(settings), device)
    inputs = records.digest_inputs(model_inputs(settings))  # what the results are of
    policy = rollout_policy(settings, models["lstm"][1])

    # 2. Fresh random games, seeded apart from every training rollout (thesis 4.3.2.2).
    fresh = seeding.int_seed(settings.seed, seeding.DNC_VS_LSTM_GAMES)
    jobs = [(game, fresh, policy) for game in range(settings.rollouts)]
    games: list = [None] * len(jobs)
    with make_executor(settings.cores, len(jobs)) as executor, \
            tqdm(total=len(jobs), unit="game", desc="fresh games", dynamic_ncols=True) as bar:
        for index, rollouts in executor.map_unordered(play_game, jobs):
            games[index] = rollouts
            bar.update()
    episodes = [as_episode(i, r) for i, r in enumerate(r for game in games for r in game)]

    # 3. Predict every s_{t+1} with each Model and score the parts; the uniform random guess.
    results = {}
    for kind, (model, _, _) in models.items():
        results[kind] = score(predictions(model, episodes, settings.batch_size, device), episodes)
    real = np.concatenate([e.states[1:] for e in episodes]).astype(np.int64)
    part, share = random_expectation(real)
    results["random"] = part.mean(0), share.mean(0)

    # 4. The table, the CSV, Figure 5.4 and the summary.
    transitions = len(real)
    print_table(results, transitions, settings.rollouts)
    folder = experiment_dir(settings) / "test"
    summary = {"settings": dataclasses.asdict(settings), "policy": policy, "games": settings.rollouts,
               "rollouts": len(episodes), "transitions": transitions,
               "models": {kind: str(path) for kind, (_, _, path) in models.items()}, "inputs": inputs,
               "shares": {c: {part: float(r[0][p]) for p, part in enumerate(PARTS)} for c, r in results.items()},
               "value_shares": {c: {part: float(r[1][p]) for p, part in enumerate(PARTS)} for c, r in results.items()}}
    write_results(folder, results, summary)
    print(f"written: {folder / RESULTS}.csv, .png, .json")
    return folder


if __name__ == "__main__":
    report_errors(main)()
