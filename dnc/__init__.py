"""A batched, vectorised PyTorch Differentiable Neural Computer (thesis 2.4, 3.2; Graves et al. 2016).

    from dnc import DNC
    model = DNC(input_size=8, output_size=8, hidden_size=64, memory_slots=32, memory_width=16)
    y, state = model(x)            # x [T, B, 8] -> y [T, B, 8]; time-major like nn.LSTM
    y, state = model(x2, state.detach())   # truncated BPTT

Two layers: the reference (`dnc.dnc.DNC.reference_step`, `dnc.addressing`, `dnc.link`,
`dnc.interface`, `dnc.state`: the equations of docs/dnc.md in plain torch) and the fast layer
(`dnc.fast`: the same values by fused autograd Functions and Numba kernels), chosen once when a
`DNC` is built (`fused=True`, the default, is the fast one). See docs/dnc.md.
"""

from .addressing import EPSILON
from .dnc import DNC
from .state import DNCState

__all__ = ["DNC", "DNCState", "EPSILON"]
