"""The no-vision Pommerman Models (thesis 4.3.1.3, 4.3.2.1) and the dnc-vs-lstm test (4.3.2.2)."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest
import torch

import model as model_stage
import random_rollouts
from envs.pommerman import FRAME_LAYOUT, PommeTeamCompetition, flatten_observation
from tests.conftest import assert_same_arrays, interrupted_then_resumed
from worldmodels import dnc_vs_lstm
from worldmodels.core.artefacts import load_npz, save_npz
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError
from worldmodels.core.settings import to_dict
from worldmodels.data import state_frames
from worldmodels.data.episodes import Episode, episode_batch, load_frame_episode
from worldmodels.memory.mdnrnn import MDNRNN, Prediction, build_model, load_model, model_loss

LSTM_TAG, DNC_TAG = "smoke/no-vision/model-lstm", "smoke/no-vision/model-dnc"
TINY = dict(hidden_dim=12, memory_slots=7, memory_width=5, read_heads=2, output="mse")


def count(module) -> int:
    return sum(p.numel() for p in module.parameters())


# ------------------------------------------------------------------------------------- the network

def lstm_parameters(x: int, h: int) -> int:
    return 4 * h * (x + h) + 2 * 4 * h  # W_ih, W_hh and two biases per gate (nn.LSTM's layout)


@pytest.mark.parametrize("tag", ["ptc/no-vision/model-lstm", "ptc/no-vision/model-dnc"])
def test_the_thesis_frame_models_have_the_sizes_of_tables_4_11_and_4_13(tag):
    settings = resolve("model", ["--tag", tag])
    z_dim, action_dim = model_stage.model_dims(settings)  # no Vision needed
    assert (z_dim, action_dim) == (375, 6)
    net = build_model(to_dict(settings) | {"z_dim": z_dim, "action_dim": action_dim})
    x, h, s = 375 + 6, 512, 375  # [s_t, one-hot a_t]; LSTM 512; s_{t+1}
    head = h * s + s  # the linear layer in place of the MDN
    if settings.model_type == "lstm":
        expected = lstm_parameters(x, h) + head
    else:
        n, w, r = 256, 64, 4  # Table 4.13 (N does not change the parameters)
        interface = r * w + 3 * w + 5 * r + 3  # keys, strengths, write key, erase, write vector, gates, modes
        expected = lstm_parameters(x + r * w, h) + (h * interface + interface) + ((h + r * w) * h + h) + head
        assert (net.core.dnc.memory_slots, net.core.dnc.memory_width, net.core.dnc.read_heads) == (n, w, r)
    assert count(net) == expected
    assert net.mdn is None and net.output == "mse"
    prediction, _ = net(torch.zeros(3, 2, 375), torch.zeros(3, 2, 6))
    assert prediction.mixture is None and prediction.mean.shape == (3, 2, 375)


def test_the_mse_is_the_mean_squared_error_over_the_valid_steps():
    rng = np.random.default_rng(0)
    mean, target = (torch.as_tensor(rng.normal(size=(5, 3, 7)), dtype=torch.float32) for _ in range(2))
    mask = torch.as_tensor([[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.bool)
    loss, mse, done_loss = model_loss(Prediction(None, mean, None), target, None, mask)
    valid = [(t, b) for t in range(5) for b in range(3) if mask[t, b]]
    direct = sum(float(((mean[t, b] - target[t, b]) ** 2).sum()) for t, b in valid) / (len(valid) * 7)
    assert mse.item() == pytest.approx(direct, rel=1e-6) and loss.item() == pytest.approx(direct, rel=1e-6)
    assert done_loss.item() == 0.0
    mean[4] = 1e6  # a padded step changes nothing
    assert model_loss(Prediction(None, mean, None), target, None, mask)[1].item() == pytest.approx(direct, rel=1e-6)


@pytest.mark.parametrize("model_type", ["lstm", "dnc"])
def test_one_step_at_a_time_equals_the_sequence_for_the_frame_model(model_type):
    torch.manual_seed(0)
    net = MDNRNN(13, 6, model_type=model_type, **TINY).double()
    s, a = torch.rand(9, 3, 13, dtype=torch.float64), torch.rand(9, 3, 6, dtype=torch.float64)
    whole, _ = net(s, a)
    state, steps = None, []
    for t in range(9):
        prediction, state = net.step(s[t], a[t], state)
        steps.append(prediction.mean)
    assert torch.allclose(torch.stack(steps), whole.mean, atol=1e-12)


# ---------------------------------------------------------------------------------------- the frame

@pytest.fixture(scope="module")
def real_frames():
    """(N, 375) int64 frames of the four views of a short random game."""
    env = PommeTeamCompetition()
    observations, _ = env.reset(seed=3)
    frames, rng = [], np.random.default_rng(0)
    for _ in range(30):
        frames += [flatten_observation(o) for o in observations.values()]
        observations, *_ = env.step({name: int(rng.integers(6)) for name in env.agents})
        if not env.agents:
            break
    return np.stack(frames).astype(np.int64)


def test_scaling_maps_every_field_onto_0_1_and_decoding_inverts_it(real_frames):
    x = state_frames.scale(real_frames)
    assert x.dtype == np.float32 and x.min() >= 0 and x.max() <= 1
    assert np.array_equal(state_frames.decode(x), real_frames)
    assert np.array_equal(state_frames.decode(x + 0.4 / (state_frames.FRAME_HIGH - state_frames.FRAME_LOW)),
                          real_frames)  # rounds to the nearest integer
    far = state_frames.decode(np.full((1, 375), 5.0))[0]  # clipped to each field's range
    assert far[FRAME_LAYOUT["board"]].max() == 13 and far[FRAME_LAYOUT["can_kick"]][0] == 1
    assert list(far[FRAME_LAYOUT["alive"]]) == [10, 11, 12, 13]
    assert state_frames.decode(np.full((1, 375), -5.0))[0][FRAME_LAYOUT["blast_strength"]][0] == 2


def test_decoding_skips_the_integers_a_value_cannot_take():
    x = np.zeros((1, 375))
    alive, blast = FRAME_LAYOUT["alive"].start, FRAME_LAYOUT["bomb_blast_strength"].start
    x[0, alive:alive + 4] = [0.8, 0.3, 0.55, 0.45]  # slot i is 0 or 10 + i: 0.8 of 10 is nearer 10 than 0
    x[0, blast:blast + 4] = np.array([1.2, 0.9, 3.4, 9.0]) / 4  # bomb blast strengths are 0, 2, 3 or 4
    decoded = state_frames.decode(x)[0]
    assert list(decoded[alive:alive + 4]) == [10, 0, 12, 0]
    assert list(decoded[blast:blast + 4]) == [2, 0, 3, 4]
    assert state_frames.decode(x[None])[0, 0, alive] == 10  # any leading shape, as (T, B, 375)


def test_identical_frames_score_one_in_every_part(real_frames):
    assert state_frames.part_correct(real_frames, real_frames).all()
    assert (state_frames.value_share(real_frames, real_frames) == 1).all()
    assert state_frames.part_correct(real_frames, real_frames).shape == (len(real_frames), 10)


def test_a_changed_position_scores_zero_for_position_and_the_board_match(real_frames):
    real = real_frames[:4]  # the first frame of each agent's view: every agent on the board
    assert state_frames.on_board(real, state_frames.own_value(real)).all()
    predicted = real.copy()
    predicted[:, FRAME_LAYOUT["position"].start] += np.where(real[:, FRAME_LAYOUT["position"].start] < 5, 1, -1)
    correct = state_frames.part_correct(predicted, real)
    parts = list(state_frames.PARTS)
    assert not correct[:, parts.index("position")].any()
    assert not correct[:, parts.index("position_on_board")].any()  # the board does not hold it there
    assert correct[:, [p not in ("position", "position_on_board") for p in parts]].all()
    assert np.allclose(state_frames.value_share(predicted, real)[:, parts.index("position")], 0.5)


def test_one_wrong_cell_fails_its_map_but_counts_as_one_of_121_values(real_frames):
    real = real_frames[:1]
    predicted = real.copy()
    predicted[0, FRAME_LAYOUT["bomb_life"].start + 60] = (real[0, FRAME_LAYOUT["bomb_life"].start + 60] + 1) % 10
    parts = list(state_frames.PARTS)
    assert list(state_frames.part_correct(predicted, real)[0]) == [p != "bomb_life" for p in parts]
    assert state_frames.value_share(predicted, real)[0, parts.index("bomb_life")] == pytest.approx(120 / 121)


def test_the_uniform_guess_scores_its_exact_expectation(real_frames):
    part, share = state_frames.random_expectation(real_frames[:4])
    expected = {"position": 1 / 121, "position_on_board": 1 / 14, "ammo": 1 / 11, "blast_strength": 1 / 3,
                "can_kick": 1 / 2, "teammate": 1 / 4, "enemies": 1 / 16, "bomb_blast_strength": 0.25 ** 121,
                "bomb_life": 0.1 ** 121, "alive": 1 / 16}
    assert np.allclose(part, [[expected[p] for p in state_frames.PARTS]] * 4, rtol=1e-12, atol=0)
    assert share[0, list(state_frames.PARTS).index("enemies")] == pytest.approx(1 / 4)
    # Drawn guesses agree with the expectation (within 5 standard errors), dead agents included.
    rng = np.random.default_rng(1)
    real = real_frames[rng.integers(0, len(real_frames), 100_000)]
    real[:50_000, FRAME_LAYOUT["board"]] = np.where(real[:50_000, FRAME_LAYOUT["board"]] >= 10, 0,
                                                    real[:50_000, FRAME_LAYOUT["board"]])  # nobody on the board
    drawn = state_frames.random_frames(rng, len(real))
    for measured, exact in ((state_frames.part_correct(drawn, real).mean(0), part_of(real)[0]),
                            (state_frames.value_share(drawn, real).mean(0), part_of(real)[1])):
        assert np.all(np.abs(measured - exact) <= 5 * np.sqrt(exact * (1 - exact) / len(real)) + 1e-12)


def part_of(real):
    part, share = state_frames.random_expectation(real)
    return part.mean(0), share.mean(0)


def test_random_guesses_take_only_possible_values():
    drawn = state_frames.random_frames(np.random.default_rng(2), 2000)
    assert set(np.unique(drawn[:, FRAME_LAYOUT["bomb_blast_strength"]])) == {0, 2, 3, 4}
    assert set(np.unique(drawn[:, FRAME_LAYOUT["alive"].start + 2])) == {0, 12}
    assert set(np.unique(drawn[:, FRAME_LAYOUT["teammate"]])) == {10, 11, 12, 13}


# ------------------------------------------------------------------------------- model.py on frames

@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Smoke Pommerman rollouts and both no-vision smoke Models (no Vision anywhere)."""
    data_dir = tmp_path_factory.mktemp("no_vision") / "data"
    flags = ["--data_dir", str(data_dir), "--cores", "1"]
    random_rollouts.main(["--tag", LSTM_TAG, *flags])
    folders = {kind: model_stage.main(["--tag", tag, *flags]) for kind, tag in (("lstm", LSTM_TAG), ("dnc", DNC_TAG))}
    return data_dir, folders


def test_the_rollouts_become_scaled_frames_and_one_hot_actions(trained):
    data_dir, _ = trained
    path = data_dir / "PommeTeamCompetition" / "smoke-no-vision-model-lstm" / "random_rollouts" / "rollout_000001.npz"
    raw = load_npz(path)
    episode = load_frame_episode((1, str(path)))
    assert episode.mu is None and episode.actions.shape == (len(raw["actions"]), 6)
    assert np.array_equal(episode.actions.argmax(1), raw["actions"][:, 0]) and (episode.actions.sum(1) == 1).all()
    assert np.array_equal(episode.inputs(None), state_frames.scale(raw["states"]))
    short = Episode(2, None, None, episode.actions[:3], episode.terminated[:3], states=episode.states[:4])
    batch = episode_batch([episode, short], np.random.default_rng(0))  # frames are not resampled
    assert batch.z.shape == (len(raw["actions"]) + 1, 2, 375) and batch.mask[:, 1].sum() == 3
    assert np.array_equal(batch.z[:, 0], state_frames.scale(raw["states"])) and (batch.z[4:, 1] == 0).all()


@pytest.mark.parametrize("kind", ["lstm", "dnc"])
def test_model_trains_on_raw_frames_end_to_end_without_a_vision(trained, kind):
    data_dir, folders = trained
    net, settings = load_model(folders[kind] / "model.npz")
    assert (settings["z_dim"], settings["action_dim"], settings["model_input"]) == (375, 6, "frames")
    assert net.model_type == kind and net.output == "mse"
    rows = list(csv.DictReader(open(folders[kind] / "log.csv")))
    assert list(rows[0]) == ["epoch", "loss", "mse", "done_loss", "val_mse", "val_done_accuracy",
                             "val_parts_accuracy", "steps_per_s"]
    assert len(rows) == 2 and 0 <= float(rows[-1]["val_parts_accuracy"]) <= 1
    assert float(rows[-1]["mse"]) < float(rows[0]["mse"])
    assert (folders[kind] / "loss.png").exists() and (folders[kind] / "samples" / "epoch_0002.png").exists()
    assert not (folders[kind] / "samples" / "dream.gif").exists()
    assert not any(p.name == "vision" for p in (data_dir / "PommeTeamCompetition").rglob("*"))
    assert model_stage.is_complete(resolve("model", ["--tag", DNC_TAG if kind == "dnc" else LSTM_TAG,
                                                     "--data_dir", str(data_dir)]))


def test_an_interrupted_frame_model_resumes_to_the_same_weights(trained, tmp_path, monkeypatch):
    argv = ["--tag", DNC_TAG, "--epoch", "3", "--cores", "1"]
    copies = {}
    for name in ("whole", "broken"):
        copies[name] = shutil.copytree(trained[0], tmp_path / name)
        shutil.rmtree(copies[name] / "PommeTeamCompetition" / "smoke-no-vision-model-dnc")  # train from scratch
    whole = model_stage.main([*argv, "--data_dir", str(copies["whole"])])
    resumed = interrupted_then_resumed(monkeypatch, model_stage, "evaluate", 2,  # in the second epoch
                                       lambda: model_stage.main([*argv, "--data_dir", str(copies["broken"])]))
    assert_same_arrays(load_npz(whole / "model.npz"), load_npz(resumed / "model.npz"))
    assert [r["mse"] for r in csv.DictReader(open(whole / "log.csv"))] == \
           [r["mse"] for r in csv.DictReader(open(resumed / "log.csv"))]


@pytest.mark.parametrize("flags, message", [
    (["--tag", "smoke/DoomTakeCover", "--model_input", "frames", "--model_output", "mse"],
     r"^--model_input frames: raw frames are Pommerman's 375-value states; --game DoomTakeCover needs "),
    (["--tag", LSTM_TAG, "--model_output", "mdn"], r"^--model_output mdn: with --model_input frames"),
    (["--tag", "smoke/PommeTeamCompetition", "--model_output", "mse"], r"^--model_output mse: the Model predicts"),
    (["--tag", LSTM_TAG, "--z_dim", "16"], r"^--z_dim 16: with --model_input frames"),
])
def test_bad_combinations_are_one_line_errors_naming_the_flag(tmp_path, flags, message):
    with pytest.raises(UserError, match=message) as error:
        model_stage.main([*flags, "--data_dir", str(tmp_path)])
    assert "\n" not in str(error.value)


def test_a_rollout_with_impossible_actions_is_named(trained, tmp_path):
    data_dir = shutil.copytree(trained[0], tmp_path / "data")
    path = data_dir / "PommeTeamCompetition" / "smoke-no-vision-model-lstm" / "random_rollouts" / "rollout_000002.npz"
    data = load_npz(path)
    save_npz(path, {k: (v + 7 if k == "actions" else v) for k, v in data.items() if k != "settings"}, data["settings"])
    with pytest.raises(UserError, match=f"{path}: 'actions' must be Pommerman's actions 0..5"):
        model_stage.main(["--tag", LSTM_TAG, "--data_dir", str(data_dir), "--cores", "1", "--no_resume"])


# ------------------------------------------------------------------------------- the dnc-vs-lstm test

def test_the_dnc_vs_lstm_test_finds_both_models_and_writes_figure_5_4(trained, capsys):
    data_dir, folders = trained
    folder = dnc_vs_lstm.main(["--tag", DNC_TAG, "--data_dir", str(data_dir), "--cores", "1", "--rollouts", "3"])
    assert folder == data_dir / "PommeTeamCompetition" / "smoke-no-vision-model-dnc" / "test"
    rows = list(csv.DictReader(open(folder / "dnc_vs_lstm.csv")))
    assert [r["part"] for r in rows] == list(state_frames.PARTS)
    assert list(rows[0]) == ["part", "label", "lstm", "dnc", "random", "lstm_values", "dnc_values", "random_values"]
    assert all(0 <= float(r[c]) <= 1 for r in rows for c in list(rows[0])[2:])
    random = {r["part"]: float(r["random"]) for r in rows}
    assert random["position"] == pytest.approx(1 / 121, abs=1e-6) and random["enemies"] == pytest.approx(1 / 16)
    assert (folder / "dnc_vs_lstm.png").stat().st_size > 0
    summary = load_json(folder / "dnc_vs_lstm.json")
    assert summary["games"] == 3 and summary["rollouts"] == 12 and summary["policy"]["max_episode_steps"] == 20
    assert summary["models"] == {k: str(folders[k] / "model.npz") for k in ("lstm", "dnc")}
    table = capsys.readouterr().out
    assert "position matches board" in table and "LSTM" in table and "DNC" in table and "RANDOM" in table
    again = dnc_vs_lstm.main(["--tag", LSTM_TAG, "--data_dir", str(data_dir), "--cores", "1", "--rollouts", "3"])
    assert (again / "dnc_vs_lstm.csv").read_text() == (folder / "dnc_vs_lstm.csv").read_text()  # same games


def load_json(path):
    import json

    return json.loads(path.read_text())


def test_the_dnc_vs_lstm_test_names_what_is_missing_or_wrong(trained, tmp_path):
    data_dir, _ = trained
    flags = ["--data_dir", str(data_dir), "--cores", "1", "--rollouts", "1"]
    with pytest.raises(UserError, match=r"^--lstm_from: name the experiment of the LSTM Model"):
        dnc_vs_lstm.main(["--dnc_from", "smoke-no-vision-model-dnc", *flags])
    with pytest.raises(UserError, match=r"nowhere/model/model.npz: no Model here"):
        dnc_vs_lstm.main(["--tag", DNC_TAG, "--lstm_from", "nowhere", *flags])
    with pytest.raises(UserError, match=r"model.npz: a dnc Model on frames; --lstm_from needs a no-vision lstm"):
        dnc_vs_lstm.main(["--tag", DNC_TAG, "--lstm_from", "smoke-no-vision-model-dnc", *flags])
    with pytest.raises(UserError, match=r"^--game DoomTakeCover: the dnc-vs-lstm test is Pommerman's"):
        dnc_vs_lstm.main(["--tag", "smoke/DoomTakeCover", *flags])
    with pytest.raises(UserError, match=r"^--rollouts: expected a value >= 1"):
        dnc_vs_lstm.main(["--tag", DNC_TAG, *flags, "--rollouts", "0"])
