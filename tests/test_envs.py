"""The pixel games (thesis 2.5.1, 2.5.2): Gymnasium's checker, seeding, and frames that respond."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import GAMES, canonical_game, game_spec, make_env
from envs.errors import GameError
from envs.take_cover import DoomTakeCover
from envs.wrappers import ResizeFrame

LEFT, RIGHT, NOTHING = np.array([1, 0]), np.array([0, 1]), np.array([0, 0])


def play(env, seed: int, actions) -> tuple[np.ndarray, np.ndarray]:
    frame, _ = env.reset(seed=seed)
    frames, rewards = [frame], []
    for action in actions:
        frame, reward, terminated, truncated, _ = env.step(action)
        frames.append(frame)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.stack(frames), np.array(rewards)


@pytest.fixture(scope="module")
def doom():
    env = make_env("DoomTakeCover")
    yield env
    env.close()


@pytest.fixture(scope="module")
def car():
    env = make_env("CarRacing", max_episode_steps=200)
    yield env
    env.close()


@pytest.mark.parametrize("name", ["CarRacing-v0", "DoomTakeCover-v0", "PommeTeamCompetition-v0",
                                  "CarRacing", "DoomTakeCover"])
def test_thesis_spellings_are_accepted(name):
    assert canonical_game(name) in GAMES


def test_unknown_game_names_the_flag():
    with pytest.raises(GameError, match=r"--game Pong: unknown game"):
        canonical_game("Pong")


def test_take_cover_passes_the_gymnasium_checker():
    env = DoomTakeCover()
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_resized_envs_pass_the_gymnasium_checker(doom, car):
    for env in (doom, car):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the checker notes that the env is wrapped
            check_env(env, skip_render_check=True)


@pytest.mark.parametrize("env_name", ["doom", "car"])
def test_frames_are_64x64x3_uint8(env_name, request):
    env = request.getfixturevalue(env_name)
    frame, _ = env.reset(seed=0)
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    assert env.observation_space.shape == (64, 64, 3)


def test_take_cover_same_seed_same_episode(doom):
    actions = [LEFT] * 40 + [RIGHT] * 40 + [NOTHING] * 300
    a_frames, a_rewards = play(doom, 11, actions)
    b_frames, b_rewards = play(doom, 11, actions)
    assert a_frames.shape == b_frames.shape and (a_frames == b_frames).all()
    assert (a_rewards == b_rewards).all()
    c_frames, _ = play(doom, 12, actions)
    n = min(len(a_frames), len(c_frames))
    assert (a_frames[:n] != c_frames[:n]).any()


def test_car_racing_same_seed_same_episode(car):
    actions = [np.array([0.0, 1.0, 0.0])] * 60 + [np.array([-1.0, 0.5, 0.0])] * 40
    a_frames, a_rewards = play(car, 5, actions)
    b_frames, b_rewards = play(car, 5, actions)
    assert (a_frames == b_frames).all() and (a_rewards == b_rewards).all()
    c_frames, _ = play(car, 6, actions)
    assert (a_frames != c_frames).any()  # another seed, another track


def test_take_cover_frames_change_and_respond_to_actions(doom):
    left, rewards = play(doom, 3, [LEFT] * 60)
    right, _ = play(doom, 3, [RIGHT] * 60)
    assert (left[0] == right[0]).all()  # the same start
    assert np.abs(left[-1].astype(int) - left[0]).mean() > 2  # the view moved
    assert np.abs(left[-1].astype(int) - right[-1]).mean() > 2  # and not the same way
    assert (rewards == 1).all()  # 1 per step survived


def test_take_cover_episode_ends_with_death(doom):
    _, rewards = play(doom, 0, [NOTHING] * 2000)
    assert 50 < len(rewards) < 2000  # standing still, a fireball comes (about 160 steps)


def test_take_cover_truncates_at_the_cap():
    env = make_env("DoomTakeCover", max_episode_steps=25)
    try:
        env.reset(seed=0)
        for _ in range(25):
            _, _, terminated, truncated, _ = env.step(LEFT)
        assert truncated and not terminated
    finally:
        env.close()


def test_car_racing_frames_respond_to_actions(car):
    gas, _ = play(car, 2, [np.array([0.0, 1.0, 0.0])] * 80)
    turn, _ = play(car, 2, [np.array([0.0, 1.0, 0.0])] * 50 + [np.array([1.0, 0.3, 0.0])] * 30)
    assert (gas[50] == turn[50]).all()
    assert (gas[-1] != turn[-1]).any()
    assert np.abs(gas[-1].astype(int) - gas[0]).mean() > 2


def test_take_cover_refuses_bad_actions(doom):
    doom.reset(seed=0)
    with pytest.raises(ValueError, match="two 0/1 buttons"):
        doom.step(np.array([2, 0]))
    with pytest.raises(ValueError, match="two 0/1 buttons"):
        doom.step(np.array([1, 0, 0]))


def test_envs_write_nothing_into_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for game in ("DoomTakeCover", "CarRacing"):
        env = make_env(game, max_episode_steps=5)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()
    assert list(tmp_path.iterdir()) == []


def test_resize_wrapper_validates_frames():
    class Gray(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (32, 32), np.uint8)
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) uint8 Box"):
        ResizeFrame(Gray())

    class Liar(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (32, 32, 3), np.uint8)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            return np.zeros((32, 32, 3), np.float32), {}

    with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) uint8 frame, got ndarray"):
        ResizeFrame(Liar()).reset()


def test_resize_uses_area_interpolation():
    class Checker(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (128, 128, 3), np.uint8)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            board = (np.indices((128, 128)).sum(0) % 2 * 255).astype(np.uint8)
            return np.repeat(board[..., None], 3, axis=2), {}

    frame, _ = ResizeFrame(Checker(), 64).reset()
    # Averaging 2x2 blocks of a checkerboard gives mid-grey; sampling would give black or white.
    assert np.abs(frame.astype(int) - 127).max() <= 1


def test_game_specs_match_the_envs(doom, car):
    for env, name in ((doom, "DoomTakeCover"), (car, "CarRacing")):
        spec = game_spec(name)
        assert env.action_space.shape == (spec.action_dim,)


# ------------------------------------------------------------------ CarRacing drawn faster, the same

def test_car_racing_points_are_placed_as_pygame_places_them():
    """`envs.car_racing.placed`: bit for bit what `Vector2.rotate_rad`, the zoom and the translation give
    each point (Gymnasium's `_draw_colored_polygon`), at angles of both signs and beyond a turn; within
    `Vector2`'s epsilon of a right angle `rotation` hands the frame back to Gymnasium's code."""
    import math

    from pygame.math import Vector2

    from envs import car_racing

    rng = np.random.default_rng(0)
    points = rng.uniform(-400, 400, (50, 4, 2))
    for angle in (*rng.uniform(-20, 20, 30), 0.3, -0.3, 7.0, -7.0):
        zoom, translation = rng.uniform(1, 20), tuple(rng.uniform(-3000, 3000, 2))
        got = car_racing.placed(points, car_racing.rotation(angle), zoom, translation)
        want = [[(v[0] * zoom + translation[0], v[1] * zoom + translation[1])
                 for v in (Vector2(tuple(p)).rotate_rad(angle) for p in poly)] for poly in points]
        assert got.tolist() == [[list(p) for p in poly] for poly in want]
    for angle in (0.0, math.pi / 2, -math.pi, 3 * math.pi / 2 + 1e-7, 2 * math.pi - 1e-9, 4 * math.pi):
        assert car_racing.rotation(angle) is None


@pytest.mark.parametrize("seed", [0, 3])
def test_car_racing_draws_the_frames_gymnasium_draws(seed):
    """Whole episodes of `envs.car_racing.CarRacing` and Gymnasium's own, the same seed and random
    actions (the opening zoom, turns, tiles visited and their colour changing, the car leaving the
    road): every frame equal pixel for pixel, and every reward and ending."""
    from gymnasium.envs.box2d.car_racing import CarRacing as GymnasiumCarRacing

    from envs.car_racing import CarRacing

    ours, theirs = CarRacing(), GymnasiumCarRacing()
    try:
        a, _ = ours.reset(seed=seed)
        b, _ = theirs.reset(seed=seed)
        assert np.array_equal(a, b)
        rng = np.random.default_rng(seed)
        for _ in range(250):
            action = np.array([rng.uniform(-1, 1), rng.uniform(0.3, 1), rng.uniform(0, 0.1)])
            got, want = ours.step(action), theirs.step(action)
            assert np.array_equal(got[0], want[0]) and got[1:4] == want[1:4]
            if got[2]:
                break
        assert ours.tile_visited_count == theirs.tile_visited_count > 0
    finally:
        ours.close()
        theirs.close()


def test_car_racing_is_the_fast_drawing():
    env = make_env("CarRacing")
    try:
        from envs.car_racing import CarRacing

        assert isinstance(env.unwrapped, CarRacing) and env.spec.max_episode_steps == 1000
    finally:
        env.close()


def test_car_racing_draws_with_gymnasium_where_its_first_frame_differs(monkeypatch):
    """Where the fast drawing's first frame differs from Gymnasium's (another pygame or Gymnasium),
    the process warns once and every frame is Gymnasium's."""
    from gymnasium.envs.box2d.car_racing import CarRacing as GymnasiumCarRacing

    from envs.car_racing import CarRacing

    monkeypatch.setattr(CarRacing, "verified", None)
    monkeypatch.setattr(CarRacing, "_draw_road", lambda self, zoom, translation, cos_sin: None)  # draws nothing
    ours, theirs = CarRacing(), GymnasiumCarRacing()
    try:
        with pytest.warns(UserWarning, match="the fast drawing differs from Gymnasium's"):
            a, _ = ours.reset(seed=5)
        assert CarRacing.verified is False
        b, _ = theirs.reset(seed=5)
        assert np.array_equal(a, b)
        for _ in range(5):
            assert np.array_equal(ours.step(np.array([0.2, 0.5, 0.0]))[0], theirs.step(np.array([0.2, 0.5, 0.0]))[0])
    finally:
        ours.close()
        theirs.close()
