"""The Controller: a linear map from what it reads to an action (thesis 3.1.4, 3.3.2).

Two action calculations (thesis 3.3.2):

1. `weights_type 1`: `a = tanh(W [z, h] + b)`, one output per action (CarRacing: steer, gas,
   brake; 3 x (32 + 256) + 3 = 867 parameters, Table 4.3).
2. `weights_type 2`: one scalar `tanh(w . [z, h, c])` whose range (-1, 1) is split into equal parts,
   one per discrete action (Take Cover: left, nothing, right; 64 + 512 + 512 = 1,088 parameters,
   Table 4.6).

Pommerman uses method 1 over its six actions with `tanh(W [s, h, c] + b)` (Table 4.12: 8,400
parameters) and plays the action whose output is largest.

A batch of controllers acts at once: `params` (B, n) holds one candidate per row, so a whole
CMA-ES generation can act in one call (the batched dream, stage 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from worldmodels.core.errors import UserError

INPUT_NAMES = ("z", "h", "c", "s")


@dataclass(frozen=True)
class ControllerShape:
    """The layout of a controller's parameter vector."""

    game: str
    weights_type: int
    inputs: tuple[str, ...]  # what it reads, in order: z, h, c (and s, Pommerman's raw frame)
    input_dim: int
    outputs: int  # rows of W
    bias: bool

    @property
    def parameters(self) -> int:
        return self.outputs * self.input_dim + (self.outputs if self.bias else 0)


def controller_shape(game: str, weights_type: int, inputs: str | None, z_dim: int, hidden_dim: int,
                     action_dim: int, frame_dim: int = 0) -> ControllerShape:
    """The controller of thesis 3.3.2 for these sizes; `inputs` like "z,h" (None: the type's default)."""
    names = tuple((inputs or ("z,h" if weights_type == 1 else "z,h,c")).split(","))
    unknown = [name for name in names if name not in INPUT_NAMES]
    if unknown or len(set(names)) != len(names):
        raise UserError(f"--controller_inputs {inputs}: expected distinct names from {', '.join(INPUT_NAMES)}")
    sizes = {"z": z_dim, "h": hidden_dim, "c": hidden_dim, "s": frame_dim}
    if weights_type == 2 and game != "DoomTakeCover":
        raise UserError(f"--weights_type 2: the split scalar action is defined for Take Cover's three "
                        f"actions (thesis 3.3.2), not {game}")
    outputs = action_dim if weights_type == 1 else 1
    return ControllerShape(game, weights_type, names, sum(sizes[n] for n in names), outputs,
                           bias=weights_type == 1)


def controller_features(shape: ControllerShape, z: torch.Tensor, state, frame: torch.Tensor | None = None):
    """[z, h, c, ...] (B, F) for the inputs of `shape`; `state` is the Model's (with `h` and `c`)."""
    parts = {"z": lambda: z, "h": lambda: state.h, "c": lambda: state.c, "s": lambda: frame}
    return torch.cat([parts[name]() for name in shape.inputs], dim=-1)


def controller_linear(shape: ControllerShape, params: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """W x + b for each row: `params` (B, n), `features` (B, F) -> (B, outputs)."""
    weights = params[:, :shape.outputs * shape.input_dim].view(-1, shape.outputs, shape.input_dim)
    out = torch.einsum("bof,bf->bo", weights, features)
    if shape.bias:
        out = out + params[:, shape.outputs * shape.input_dim:]
    return out


def controller_output(shape: ControllerShape, params: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """tanh(W x + b) for each row: `params` (B, n), `features` (B, F) -> (B, outputs) in (-1, 1)."""
    return torch.tanh(controller_linear(shape, params, features))


def to_env_actions(shape: ControllerShape, out: torch.Tensor) -> torch.Tensor:
    """The game's actions (B, A) from the controller's outputs (B, outputs)."""
    if shape.weights_type == 2:  # Take Cover: (-1, -1/3] left, (-1/3, 1/3] nothing, (1/3, 1) right
        s = out[:, 0]
        return torch.stack([s <= -1 / 3, s > 1 / 3], dim=1).to(out.dtype)
    if shape.game == "CarRacing":  # steer in (-1, 1); gas and brake in [0, 1] (as World Models)
        return torch.stack([out[:, 0], (out[:, 1] + 1) / 2, out[:, 2].clamp(min=0)], dim=1)
    if shape.game == "DoomTakeCover":  # a button is pressed when its output is positive
        return (out > 0).to(out.dtype)
    if shape.game == "PommeTeamCompetition":  # one output per action (method 1): the largest one's index
        return out.argmax(dim=1, keepdim=True).to(out.dtype)
    raise UserError(f"--game {shape.game}: no action mapping for weights_type {shape.weights_type}")


def act(shape: ControllerShape, params: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """Actions (B, A) of a batch of controllers."""
    if shape.game == "PommeTeamCompetition":
        # The index of the largest tanh(W x + b) is that of the largest W x + b (tanh is increasing);
        # taken before tanh, outputs that saturate to 1.0 in float32 do not tie (and favour action 0).
        return to_env_actions(shape, controller_linear(shape, params, features))
    return to_env_actions(shape, controller_output(shape, params, features))
