"""The Model: an MDN-RNN predicting z_{t+1} from [z_t, a_t] (thesis 2.2, 3.1.3, 3.2.3).

The recurrent layer is an LSTM (the MDN-LSTM) or a DNC (the MDN-DNC) with the same hidden size
(thesis 5.4); an MDN head gives the mixture over z_{t+1} and, with `predict_done`, a second head
the logit of "done" (the episode ends after this step, thesis 3.1.3). Time-major, like `nn.LSTM`:
inputs (T, B, .), states with one row per sample.

The no-vision Pommerman Models (thesis 4.3.1.3, 4.3.2.1) are the same network with `z` the scaled
375-value raw frame s_t (`worldmodels.data.state_frames`), `a` the one-hot action, and
`output="mse"`: a linear layer predicting s_{t+1} directly in place of the MDN, trained with the
squared error.

Both recurrent layers expose what the World Models controller reads (thesis 3.3.2): `state.h`
and `state.c` (B, H), the (controller) LSTM's hidden and cell state; the DNC's state also holds
its read vectors `state.r` (B, R, W).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from dnc import DNC
from worldmodels.core.artefacts import load_npz
from worldmodels.core.checkpoints import load_module
from worldmodels.core.errors import UserError
from worldmodels.core.settings import ModelSettings
from worldmodels.memory.mdn import MDNHead, Mixture, mdn_nll

DONE_POS_WEIGHT = ModelSettings.done_pos_weight
"""The weight of the positive class in the done loss, where none is given: the setting's default
(Ha and Schmidhuber 2018), one value for the loss, the module and old files."""


class LSTMState(NamedTuple):
    """`h`, `c`: (B, H)."""

    h: torch.Tensor
    c: torch.Tensor

    def detach(self) -> LSTMState:
        return LSTMState(self.h.detach(), self.c.detach())

    def reset(self, mask: torch.Tensor) -> LSTMState:
        """Zero the rows whose `mask` (B,) is True."""
        keep = (~mask.to(self.h.device)).to(self.h.dtype).unsqueeze(-1)
        return LSTMState(self.h * keep, self.c * keep)


class LSTMCore(nn.Module):
    def __init__(self, input_size: int, hidden_size: int):
        super().__init__()
        self.hidden_size = hidden_size
        self.lstm = nn.LSTM(input_size, hidden_size)

    def initial_state(self, batch: int, device=None) -> LSTMState:
        weight = self.lstm.weight_ih_l0
        zeros = torch.zeros(batch, self.hidden_size, device=device or weight.device, dtype=weight.dtype)
        return LSTMState(zeros, zeros.clone())

    def forward(self, x: torch.Tensor, state: LSTMState, in_place: bool = False) -> tuple[torch.Tensor, LSTMState]:
        """`x` (T, B, X) -> features (T, B, H), new state (`in_place` is the DNC's; an LSTM state is small)."""
        if x.shape[0] == 1:  # one step: nn.LSTM's sequence kernel costs ~1 ms of set-up per call on CPU
            h, c = self.cell(x[0], state)
            return h.unsqueeze(0), LSTMState(h, c)
        out, (h, c) = self.lstm(x, (state.h.unsqueeze(0), state.c.unsqueeze(0)))
        return out, LSTMState(h[0], c[0])

    def cell(self, x: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, torch.Tensor]:
        """One LSTM step with nn.LSTM's parameters and gate order (i, f, g, o): `x` (B, X) -> h, c (B, H)."""
        lstm = self.lstm
        gates = torch.addmm(lstm.bias_ih_l0 + lstm.bias_hh_l0, x, lstm.weight_ih_l0.t())
        gates = gates + state.h @ lstm.weight_hh_l0.t()
        i, f, g, o = gates.chunk(4, dim=1)
        c = torch.sigmoid(f) * state.c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c), c


def select_rows(state, rows: torch.Tensor):
    """The rows `rows` (a (B,) mask or indices) of a Model's recurrent state (`LSTMState` or the
    DNC's: named tuples of (B, ...) tensors)."""
    return type(state)(*(t[rows] for t in state))


class DNCCore(nn.Module):
    """The DNC as a recurrent layer: its output y_t (B, H) feeds the heads."""

    def __init__(self, input_size: int, hidden_size: int, memory_slots: int, memory_width: int,
                 read_heads: int, sparse_k: int, memory_checkpoint: int = 0):
        super().__init__()
        self.dnc = DNC(input_size, hidden_size, hidden_size, memory_slots, memory_width, read_heads, sparse_k,
                       memory_checkpoint=memory_checkpoint)

    def initial_state(self, batch: int, device=None, memory_slots: int | None = None):
        return self.dnc.initial_state(batch, memory_slots=memory_slots, device=device)

    def forward(self, x: torch.Tensor, state, in_place: bool = False):
        return self.dnc(x, state, in_place)


class Prediction(NamedTuple):
    mixture: Mixture | None  # the MDN's output (None for an MSE model)
    mean: torch.Tensor | None  # (T, B, z) the direct prediction of an MSE model
    done_logit: torch.Tensor | None  # (T, B), with predict_done


class MDNRNN(nn.Module):
    """[z_t, a_t] -> recurrent layer -> mixture over z_{t+1}, or with `output="mse"` z_{t+1} itself
    (and the done logit)."""

    def __init__(self, z_dim: int, action_dim: int, hidden_dim: int = 256, mixtures: int = 5,
                 layout: str = "per_dimension", model_type: str = "lstm", predict_done: bool = False,
                 memory_slots: int = 256, memory_width: int = 64, read_heads: int = 4, sparse_k: int = 0,
                 output: str = "mdn", done_pos_weight: float = DONE_POS_WEIGHT, memory_checkpoint: int = 0):
        super().__init__()
        self.z_dim, self.action_dim, self.hidden_dim = z_dim, action_dim, hidden_dim
        self.model_type, self.output = model_type, output
        if model_type == "lstm":
            self.core = LSTMCore(z_dim + action_dim, hidden_dim)
        elif model_type == "dnc":
            self.core = DNCCore(z_dim + action_dim, hidden_dim, memory_slots, memory_width, read_heads, sparse_k,
                                memory_checkpoint)
        else:
            raise ValueError(f"MDNRNN: model_type must be lstm or dnc, got {model_type!r}")
        self.mdn = MDNHead(hidden_dim, z_dim, mixtures, layout) if output == "mdn" else None
        self.linear = nn.Linear(hidden_dim, z_dim) if output == "mse" else None
        self.done = nn.Linear(hidden_dim, 1) if predict_done else None
        # The done head is trained with the positive class weighted by done_pos_weight (w), which
        # inflates its odds w-fold: the calibrated log-odds are the logit minus log w.
        self.done_log_weight = math.log(done_pos_weight)

    def initial_state(self, batch: int, device=None, **kwargs):
        return self.core.initial_state(batch, device=device, **kwargs)

    def done_probability(self, done_logit: torch.Tensor) -> torch.Tensor:
        """P(the episode ends after this step), calibrated for the training's done_pos_weight."""
        return torch.sigmoid(done_logit - self.done_log_weight)

    def forward(self, z: torch.Tensor, a: torch.Tensor, state=None,
                in_place: bool = False) -> tuple[Prediction, object]:
        """`z` (T, B, z), `a` (T, B, A) -> Prediction of step t+1 for each t, new state. `in_place`
        (no autograd): the DNC overwrites the passed state's memory and link (see `DNC.forward`)."""
        if state is None:
            state = self.initial_state(z.shape[1], z.device)
        features, state = self.core(torch.cat([z, a], dim=-1), state, in_place)  # (T, B, H)
        return Prediction(self.mdn(features) if self.mdn is not None else None,
                          self.linear(features) if self.linear is not None else None,
                          self.done(features).squeeze(-1) if self.done is not None else None), state

    def step(self, z: torch.Tensor, a: torch.Tensor, state=None,
             in_place: bool = False) -> tuple[Prediction, object]:
        """One step: `z` (B, z), `a` (B, A) -> Prediction with batch shape (B,), new state."""
        prediction, state = self(z.unsqueeze(0), a.unsqueeze(0), state, in_place)
        return Prediction(*(None if p is None else
                            (Mixture(*(t[0] for t in p)) if isinstance(p, Mixture) else p[0])
                            for p in prediction)), state


def model_loss(prediction: Prediction, target: torch.Tensor, done: torch.Tensor | None, mask: torch.Tensor,
               done_pos_weight: float = DONE_POS_WEIGHT) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The training loss over the valid steps: (total, prediction loss, done loss), batch means.

    prediction loss: the MDN's NLL of z_{t+1} summed over dimensions (eq. 3.1), or for an MSE model the
    mean squared error over the values of z_{t+1} (thesis 4.3.1.3: "trained using Mean Squared Error");
    done loss: sigmoid cross-entropy with `done_pos_weight` on the positive class (deaths are rare).
    `mask` (T, B) marks steps inside an episode; padded steps count for nothing.
    """
    weights = mask.float()
    count = weights.sum().clamp(min=1.0)
    if prediction.mixture is not None:
        per_step = mdn_nll(prediction.mixture, target)
    else:
        per_step = (prediction.mean - target).pow(2).mean(-1)  # (T, B): (1/D) sum_d (s_d - s^_d)^2
    prediction_loss = (per_step * weights).sum() / count
    done_loss = torch.zeros((), device=target.device)
    if prediction.done_logit is not None and done is not None:
        bce = F.binary_cross_entropy_with_logits(
            prediction.done_logit, done.float(), reduction="none",
            pos_weight=torch.tensor(done_pos_weight, device=target.device))
        done_loss = (bce * weights).sum() / count
    return prediction_loss + done_loss, prediction_loss, done_loss


# ------------------------------------------------------------------------------- the Model's file

MODEL_FILE = "model.npz"


def build_model(settings: dict) -> MDNRNN:
    """The MDN-RNN that `settings` (ModelSettings as a dict, with z_dim and action_dim) describe."""
    return MDNRNN(settings["z_dim"], settings["action_dim"], settings["hidden_dim"], settings["mixtures"],
                  settings["mixture_layout"], settings["model_type"], settings["predict_done"],
                  settings["memory_slots"], settings["memory_width"], settings["read_heads"],
                  settings["sparse_k"], settings["model_output"], settings.get("done_pos_weight", DONE_POS_WEIGHT),
                  settings.get("memory_checkpoint", 0))


def load_model(path, device="cpu") -> tuple[MDNRNN, dict]:
    """Rebuild the Model from its file alone: (model in eval mode, the settings that made it)."""
    data = load_npz(path)
    if "action_dim" not in data["settings"]:
        raise UserError(f"{path}: not a Model file (its settings lack action_dim)")
    model = build_model(data["settings"])
    load_module(model, data, path)
    return model.to(device).eval(), data["settings"]
