"""The tendon core: resampling to the model rate and back (`resample`), the MuJoCo
tracking loop with its per-frame QP and fidelity report (`loop`), and the two-step
simulation of stored controls (`simulate`)."""

from e2t.tendon import simulate
from e2t.tendon.loop import PRESETS, Params, TendonResult, compute_tendons

__all__ = ["PRESETS", "Params", "TendonResult", "compute_tendons", "simulate"]
