"""Every parameter of the tendon computation (`Params`), its presets (`PRESETS`:
``paper`` and ``track``, described in `e2t.tendon.loop`), and the per-frame QP status
codes the store keeps (`QP_STATUS`)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

QP_STATUS: tuple[str, ...] = ("masked", "converged", "stalled", "max_iterations", "failed", "final")
"""Per-frame status codes (uint8 index into this tuple): the status of the QP solve that
gave ``ctrl[k]``. ``masked``: not simulated (IK failure or too short a run); ``final``:
last frame of a run (nothing left to track: its control repeats the previous one)."""
STATUS_CODE = {s: i for i, s in enumerate(QP_STATUS)}
OUT_OF_RANGE_DEG = 1.0
"""deg: a frame's joint counts as out of MyoHand's range (the report, the manifest, `e2t
info`) when its conditioned reference lies further than this outside the range."""
CLIP_TOLERANCE = 1e-4
"""rad: a frame counts as clipped when a joint's reference lies further than this outside
MyoHand's range (smaller excursions are resampling ripple at a limit)."""


@dataclass(frozen=True)
class Params:
    """Every parameter of the tendon computation. Stored with the results."""

    preset: str = "track"
    tausmooth: float = 5.0
    """MuJoCo's `tausmooth` (actuator_dynprm[2]) set on every muscle, as the paper does."""
    qfrc_scaler: float = 1.0
    """paper: joint forces from inverse dynamics are divided by this (the tutorial: 100)."""
    qvel_scaler: float = 1.0
    """paper: velocity of the target state, (target - qpos)/dt divided by this (tutorial: 5)."""
    effort: float = 0.0
    """Weight of a Tikhonov term on the QP variable: makes the redundant optimum unique."""
    solver: str = "newton"
    """QP solver: ``newton`` (projected Newton, warm-started) or ``clarabel``."""
    min_run_seconds: float = 0.05
    """Valid runs shorter than this are not simulated (masked)."""
    hand: str = "right"
    """The MyoHand model: ``right`` for every session (the default: emg2pose's angles are
    in the right-hand convention and MyoHand's left hand is its mirror image, so it needs
    the same controls, see docs/tendon.md), or ``left`` (myo-sim's left hand)."""
    bandwidth_hz: float = 0.0
    """track: the desired acceleration is the reference's (finite differences) plus PD
    feedback with natural frequency `bandwidth_hz`, critically damped; 0 means dead-beat
    (land exactly on the next reference frame, like the paper)."""
    condition: bool = False
    """Condition the measured reference before tracking it, per valid run (never across
    an IK gap or a time hole): outlier rejection at 2 kHz (`outlier_*`), then a
    zero-phase low-pass at the model rate (`smooth_hz`). On for ``track``; off for
    ``paper`` (the paper's method), where it is an option. See docs/tendon.md."""
    outlier_window_s: float = 0.005
    """Hampel filter: half window (s); 0.005 s is 10 samples at 2 kHz, so outliers up to
    about 10 samples long are replaced by the local median."""
    outlier_threshold: float = 4.0
    """Hampel filter: a sample further than this many robust standard deviations from
    the local median (and further than `outlier_floor_deg`) is an outlier; 0 turns it off."""
    outlier_floor_deg: float = 0.25
    """Hampel filter: deviations below this (deg) are never outliers (flat stretches)."""
    smooth_hz: float = 10.0
    """Cutoff (-6 dB) of the zero-phase Butterworth low-pass of the reference; 0 turns it
    off. 10 Hz keeps the bandwidth of voluntary finger motion (gain > 0.98 up to 6 Hz)
    and removes the noise above it, which the loop would differentiate (docs/tendon.md)."""
    smooth_order: int = 4
    """Order of the Butterworth low-pass (run forwards and backwards: twice that)."""
    limit_margin_deg: float = 0.0
    """Conditioned references are held this far inside MyoHand's joint ranges (deg)."""
    limit_weight: float = 1.0
    """track: weight, in the force fit of the QP, of a joint while its reference is held
    inside its range by conditioning (0.01 for ``track``): MuJoCo's constraint rather
    than the muscles it shares with other joints holds it there. Measured: median joint
    error 0.126 deg against 0.188 with 1 (docs/tendon.md), for ~10% of the loop's speed."""
    wrist_weight: float = 1.0
    """track: weight of the three wrist joints (not recorded by emg2pose, referenced at
    0) in the force fit."""
    time_tolerance: float = 0.75
    """A time step further than this fraction of a sample period from 1/2000 s (a hole,
    a repeated or backwards timestamp) splits a valid run. One missing sample makes a
    step one period too long; clock jitter of real bands stays far below 0.75."""
    ctrl_bits: int = 52
    """Mantissa bits of the controls the loop applies: 52 applies them as computed
    (float64); 1..23 rounds each control, before it acts, to a float32 with this many
    mantissa bits (`e2t convert` sets it to the store's ``keep_bits``), so that the
    stored controls are exactly the ones that produced the stored states and pose.
    MyoHand driven open loop amplifies a perturbation about e-fold every 0.3-0.5 s
    (docs/tendon.md, "Simulating stored sessions"): without this, the stored, rounded
    controls would not reproduce the stored motion for more than a second or two."""

    @classmethod
    def preset_(cls, name: str, **overrides) -> Params:
        """The parameters of a preset (`paper` or `track`) with `overrides`; unknown names are an error."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; presets are {sorted(PRESETS)}")
        unknown = set(overrides) - {f.name for f in fields(cls)}
        if unknown:
            raise TypeError(f"unknown tendon parameter(s) {sorted(unknown)}")
        return replace(PRESETS[name], **overrides)

    def check(self) -> None:
        """Raise ValueError naming the first parameter out of its range."""
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}")
        if self.solver not in ("newton", "clarabel"):
            raise ValueError(f"solver must be 'newton' or 'clarabel', got {self.solver!r}")
        if self.tausmooth <= 0:
            raise ValueError("tausmooth must be positive (the QP's linearisation divides by it)")
        if self.qfrc_scaler <= 0 or self.qvel_scaler <= 0:
            raise ValueError("qfrc_scaler and qvel_scaler must be positive")
        if self.effort < 0:
            raise ValueError("effort must be >= 0")
        if self.hand not in ("right", "left"):
            raise ValueError(f"hand must be 'right' or 'left', got {self.hand!r}")
        if self.bandwidth_hz < 0:
            raise ValueError("bandwidth_hz must be >= 0")
        for k in ("outlier_window_s", "outlier_threshold", "outlier_floor_deg", "smooth_hz", "limit_margin_deg", "limit_weight", "wrist_weight", "time_tolerance"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be finite and >= 0, got {v!r}")
        if self.smooth_order < 2 or self.smooth_order % 2 or self.smooth_order > 16:
            raise ValueError(f"smooth_order must be even, 2..16, got {self.smooth_order!r}")
        if not 0 < self.time_tolerance < 1:
            raise ValueError(f"time_tolerance must be in (0, 1) sample periods, got {self.time_tolerance!r}")
        if not (1 <= self.ctrl_bits <= 23 or self.ctrl_bits == 52):
            raise ValueError(f"ctrl_bits must be in 1..23 (float32 mantissa bits) or 52 (no rounding), got {self.ctrl_bits}")


PRESETS: dict[str, Params] = {
    "paper": Params(preset="paper", tausmooth=5.0, qfrc_scaler=100.0, qvel_scaler=5.0, effort=1e-7),
    "track": Params(preset="track", tausmooth=5.0, effort=1e-6, bandwidth_hz=30.0, condition=True, limit_margin_deg=0.5, limit_weight=0.01),
}
DEFAULT_PRESET = "track"
