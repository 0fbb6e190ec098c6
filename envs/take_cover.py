"""ViZDoom's Take Cover as a Gymnasium environment (thesis 2.5.2).

The thesis drove Take Cover through a home-made wrapper because the gym-doom wrapper had been
retired (thesis 3.3.3); this one drives the `vizdoom` package's own `take_cover` scenario directly.
"""

from __future__ import annotations

import contextlib
import os
import resource
import shutil
import signal
import tempfile

import gymnasium as gym
import numpy as np

from envs import engine_watchdog
from envs.errors import EngineCrash, GameError

# The engine's shared memory, a file in /dev/shm (10.7 MB in vizdoom 1.3.2 at 160x120, 10.8 MB at
# 320x240), falls under the file-size limit (`ulimit -f`); below it the engine cannot start, and
# the binding crashes (SIGSEGV) instead of raising. 16 MiB leaves room for other versions.
ENGINE_FILE_SIZE = 16 * 2**20

# What the binding raises when its engine died or broke mid-episode (killed, out of memory); the
# names that exist depend on the version.
_ENGINE_ERRORS = ("ViZDoomUnexpectedExitException", "ViZDoomIsNotRunningException", "ViZDoomErrorException",
                  "SignalException", "MessageQueueException", "SharedMemoryException")


class DoomTakeCover(gym.Env):
    """Dodge the fireballs of the monsters across the room for as long as possible.

    ## Description
    ViZDoom's `take_cover` scenario (`take_cover.cfg`, skill 4): the player stands at one wall of a
    room; monsters on the far side shoot fireballs. The task is solved at 750 steps survived
    (thesis 2.5.2).

    ## Action Space
    `MultiBinary(2)`, the two buttons of thesis 2.5.2: `[1, 0]` move left, `[0, 1]` move right,
    `[0, 0]` and `[1, 1]` do nothing. Float arrays of 0.0/1.0 (as Algorithm 1 draws them) are accepted.

    ## Observation Space
    `Box(0, 255, (120, 160, 3), uint8)`: the RGB screen at 160x120, a quarter of the scenario's
    320x240, which halves the cost of a step (`resolution="320x240"` restores it). `make_env` resizes
    it to 64x64x3. After the player dies the engine has no screen; the last one is repeated.

    ## Rewards
    1 per step survived (the scenario's living reward; one step is one tic, 1/35 s).

    ## Episode Termination
    Terminated when the player dies. `make_env` truncates at 2,100 steps, World Models' cap.

    ## Arguments
    `render_mode`: None or "rgb_array" (the last screen). `resolution`: "160x120" or "320x240".

    ## Version History
    - v0: first version (vizdoom 1.2+, Gymnasium 1.0+).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 35}

    def __init__(self, render_mode: str | None = None, resolution: str = "160x120"):
        import vizdoom  # lazy: the engine's binding loads only when a game is built

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"DoomTakeCover: render_mode must be None or 'rgb_array', got {render_mode!r}")
        resolutions = {"160x120": vizdoom.ScreenResolution.RES_160X120,
                       "320x240": vizdoom.ScreenResolution.RES_320X240}
        if resolution not in resolutions:
            raise ValueError(f"DoomTakeCover: resolution must be one of {list(resolutions)}, got {resolution!r}")
        self.render_mode = render_mode
        width, height = map(int, resolution.split("x"))
        self.action_space = gym.spaces.MultiBinary(2)
        self.observation_space = gym.spaces.Box(0, 255, (height, width, 3), np.uint8)
        _check_file_size_limit()

        # ViZDoom writes an ini file and a working folder; keep both out of the user's directory.
        self._workdir = tempfile.mkdtemp(prefix="vizdoom-")
        game = vizdoom.DoomGame()
        game.load_config(os.path.join(vizdoom.scenarios_path, "take_cover.cfg"))
        game.set_screen_resolution(resolutions[resolution])
        game.set_screen_format(vizdoom.ScreenFormat.RGB24)
        game.set_window_visible(False)
        game.set_sound_enabled(False)
        game.set_doom_config_path(os.path.join(self._workdir, "_vizdoom.ini"))
        self._errors = tuple(getattr(vizdoom, name) for name in _ENGINE_ERRORS if hasattr(vizdoom, name))
        # The engine's command line holds its config folder: the watchdog kills it by that if this
        # process dies without closing it (kill -9), even while it is still starting.
        engine_watchdog.watch(self._workdir + os.sep)
        self._game = game
        try:
            with contextlib.chdir(self._workdir), _sigint_blocked():
                game.init()
        except BaseException:
            self.close()  # a Ctrl-C held off during init() is raised here: close the engine it started
            raise
        self._screen = np.zeros(self.observation_space.shape, np.uint8)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # The engine's own generator is reseeded from ours, so reset(seed=s) replays one episode.
        with self._engine_crashes():
            self._game.set_seed(int(self.np_random.integers(0, 2**31 - 1)))
            self._game.new_episode()
            self._screen = self._read_screen()
        return self._screen, {}

    def step(self, action):
        buttons = np.asarray(action)
        if buttons.shape != (2,) or not ((buttons == 0) | (buttons == 1)).all():
            raise ValueError(f"DoomTakeCover: expected an action of two 0/1 buttons, got {action!r}")
        with self._engine_crashes():
            reward = float(self._game.make_action([int(b) for b in buttons]))
            terminated = self._game.is_episode_finished()
            if not terminated:
                self._screen = self._read_screen()
        return self._screen, reward, terminated, False, {}

    def render(self):
        if self.render_mode == "rgb_array":
            return self._screen
        return None

    def close(self):
        if getattr(self, "_game", None) is not None:
            with contextlib.suppress(*self._errors):  # an engine that crashed is closed already
                self._game.close()
            self._game = None
        if getattr(self, "_workdir", None):
            shutil.rmtree(self._workdir, ignore_errors=True)
            engine_watchdog.forget(self._workdir + os.sep)
            self._workdir = None

    def _read_screen(self) -> np.ndarray:
        state = self._game.get_state()
        return self._screen if state is None else np.ascontiguousarray(state.screen_buffer)

    @contextlib.contextmanager
    def _engine_crashes(self):
        """The binding's errors of a dead or broken engine, as `EngineCrash` (the episode can be
        replayed from its seed with a fresh engine)."""
        try:
            yield
        except self._errors as error:
            raise EngineCrash(f"ViZDoom's engine crashed ({type(error).__name__}: {error})") from error


@contextlib.contextmanager
def _sigint_blocked():
    """Start the engine with SIGINT blocked (a native thread forks it, inheriting this thread's
    mask, which exec keeps). A Ctrl-C at the terminal signals the whole foreground process group:
    an engine interrupted while it starts makes the binding crash (SIGSEGV in DoomController::close,
    vizdoom 1.3.2), and one interrupted later dies before this process can close it. The process
    that started it closes it instead; a Ctrl-C meanwhile is held off until init() returns."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _check_file_size_limit() -> None:
    """Refuse a file-size limit too small for the engine's shared memory, on which the binding
    would crash (SIGSEGV) instead of raising."""
    limit, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    if limit != resource.RLIM_INFINITY and limit < ENGINE_FILE_SIZE:
        raise GameError(f"/dev/shm: ViZDoom's engine needs a file-size limit (ulimit -f) of at least "
                        f"{ENGINE_FILE_SIZE // 1024} KiB for its shared memory; it is {limit // 1024} KiB here")
