"""The tendon core: resampling to the model rate and back (`resample`), the parameters
and presets (`params`), MyoHand driven along one valid run with its per-frame QP
(`engine`), a session's tracking loop with its fidelity report (`loop`), and the two-step
simulation of stored controls (`simulate`)."""

from e2t.tendon import simulate
from e2t.tendon.params import PRESETS, Params
from e2t.tendon.loop import TendonResult, compute_tendons

__all__ = ["PRESETS", "Params", "TendonResult", "compute_tendons", "simulate"]
