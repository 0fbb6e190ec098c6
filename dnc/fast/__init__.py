"""The DNC's fast layer: the reference step's values, faster and with less kept for backward.

A `DNC` built with `fused=True` (the default) steps with `Stepper` (`dnc.fast.step`), whose
step mirrors `DNC.reference_step` line by line. What makes it fast:

* `controller`, `addressing`, `link`: hand-written autograd Functions that fuse several
  equations each and save only what their backward cannot cheaply recompute (mostly the state's
  own tensors, which the neighbouring steps keep anyway);
* `kernels`: Numba kernels for those Functions on the CPU, one pass over the memory or the link
  per direction; `threads`: how they share the CPU's threads and survive a fork;
* `memory_tape`: `memory_checkpoint=S`, the memory kept for backward every `S` steps only;
* `perf`: optional process-wide settings (glibc's allocator, OpenMP's spinning) and the count of
  saved bytes the benchmark reports.

The tests compare every Function and the whole step with the reference layer (`dnc.addressing`,
`dnc.link`, `dnc.interface`, `DNC.reference_step`), in values and gradients, on every path
(dense and sparse, with and without autograd, kernels or torch, in place, memory checkpoint).
"""

from .step import Stepper

__all__ = ["Stepper"]
