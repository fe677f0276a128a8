"""Type stubs of the compiled module e2t._core."""

from collections.abc import Sequence
from typing import final

import numpy as np
import numpy.typing as npt

__version__: str
# each section below extends __all__ with the names it declares
__all__ = ["__version__"]

# --- qp/muscle (begin)
# MuJoCo's muscle functions vectorised over muscles, the box-QP solvers and the
# per-frame tendon step (e2t-core's muscle, boxqp and tendon modules). Inputs are
# anything numpy converts to float64; outputs are float64 arrays. Shape mismatches
# raise ValueError.

__all__ += [
    "TendonStepper",
    "boxqp_solve",
    "muscle_bias",
    "muscle_dynamics",
    "muscle_gain",
    "next_activation",
]

_F = npt.ArrayLike
_A = npt.NDArray[np.float64]

def muscle_gain(length: _F, velocity: _F, lengthrange: _F, acc0: _F, gainprm: _F) -> _A:
    """Per-muscle ``mju_muscleGain``: length, velocity, acc0 (n,), lengthrange (n, 2),
    gainprm (n, >=9; the first 9 columns are used)."""

def muscle_bias(length: _F, lengthrange: _F, acc0: _F, biasprm: _F) -> _A:
    """Per-muscle ``mju_muscleBias``; biasprm (n, >=9)."""

def muscle_dynamics(ctrl: _F, act: _F, dynprm: _F) -> _A:
    """Per-muscle ``mju_muscleDynamics``; dynprm (n, >=3) = (tau_act, tau_deact, tausmooth)."""

def next_activation(
    ctrl: _F, act: _F, dynprm: _F, dt: float, actrange: _F | None = None
) -> _A:
    """``act + dt * mju_muscleDynamics(ctrl, act, dynprm)`` (mj_step's Euler update),
    clamped to ``actrange`` (n, 2) when given, as MuJoCo does for actlimited actuators."""

def boxqp_solve(
    p: _F,
    q: _F,
    lb: _F,
    ub: _F,
    x0: _F | None = None,
    solver: str = "newton",
) -> tuple[_A, str, int]:
    """Solve ``min 1/2 x'Px + q'x`` s.t. ``lb <= x <= ub`` (P symmetric PSD, bounds may be
    infinite). ``solver`` is "newton" (projected Newton, warm-started from ``x0``
    clamped into the bounds) or "clarabel". Returns ``(x, status, iterations)``;
    status is one of "converged", "stalled" (near-optimal), "max_iterations",
    "no_descent", "factorization_failed", "unbounded", "non_finite_input",
    "invalid_bounds", "dimension_mismatch", "solver_failed"."""

@final
class TendonStepper:
    """The per-frame tendon QP of the emg2tendon paper with its warm start.

    lengthrange (nu, 2), acc0 (nu,), gainprm and biasprm (nu, >=9), dynprm (nu, >=3)
    with tausmooth > 0; dt the model time step; solver "newton" or "clarabel";
    effort >= 0 adds ``effort * I`` to P (a Tikhonov term making the minimiser unique).
    """

    def __new__(
        cls,
        lengthrange: _F,
        acc0: _F,
        gainprm: _F,
        biasprm: _F,
        dynprm: _F,
        dt: float,
        solver: str = "newton",
        effort: float = 0.0,
    ) -> TendonStepper: ...
    def step(
        self, qfrc: _F, moment: _F, length: _F, velocity: _F, act: _F
    ) -> tuple[_A, _A, str, int]:
        """qfrc (nv,), moment (nu, nv) dense actuator-major, length/velocity/act (nu,).
        Returns ``(ctrl, act_next, status, iterations)``; ctrl and act_next are NaN when
        the frame's QP could not be formed (status "non_finite_input"/"invalid_bounds")."""
    def run(
        self, qfrc: _F, moment: _F, length: _F, velocity: _F, act0: _F
    ) -> tuple[_A, _A, list[str], npt.NDArray[np.int64]]:
        """T frames with the activation chained internally: qfrc (T, nv), moment
        (T, nu, nv), length/velocity (T, nu), act0 (nu,). Returns ``(ctrl (T, nu),
        act (T, nu) after each step, statuses, iterations (T,))``."""
    def reset(self) -> None:
        """Drop the warm start."""
    @property
    def last_objective(self) -> float | None: ...
    @property
    def nu(self) -> int: ...
    @property
    def dt(self) -> float: ...
    @property
    def effort(self) -> float: ...
    @property
    def solver(self) -> str: ...

# --- qp/muscle (end)

# --- resample (begin)
# Rational polyphase resampling (e2t-core's resample module). Signals are time-major
# numpy arrays, (T,) or (T, C), of float64 or float32; outputs are float64. Output k is
# the band-limited signal at input time k*down/up (no delay); T inputs give
# ceil(T*up/down) outputs. Anti-aliasing: Kaiser-windowed sinc, stop band from the lower
# Nyquist frequency with `atten_db` of attenuation, pass band up to (1 - transition) of
# it. Ends are extended by odd reflection (constants and ramps are kept exactly). A
# reduced ratio of 1/1 is an exact copy. Invalid input raises ValueError.

__all__ += ["Resampler", "interp_to_times", "resample"]

_Sig = npt.NDArray[np.float64] | npt.NDArray[np.float32]

def resample(
    x: _Sig,
    up: int,
    down: int,
    *,
    atten_db: float = 80.0,
    transition: float = 0.2,
) -> npt.NDArray[np.float64]:
    """Resample ``x`` (T,) or (T, C) by ``up/down`` (reduced by their gcd). Returns
    (ceil(T*up/down),) or (ceil(T*up/down), C); output k is at input time k*down/up."""

def interp_to_times(
    x: _Sig,
    t0: float,
    rate: float,
    times: npt.NDArray[np.float64],
    *,
    up: int | None = None,
    down: int | None = None,
    atten_db: float = 80.0,
    transition: float = 0.2,
) -> npt.NDArray[np.float64]:
    """Values of ``x`` ((n,) or (n, C), sample m at ``t0 + m/rate``) at the sorted 1-D
    float64 ``times``: polyphase resampling by up/down onto the grid
    ``t0 + j*down/(up*rate)``, then linear interpolation between grid samples (exact on
    the grid, to 1e-9 of a grid step). With up and down both None, the ratio is
    estimated from the median spacing of ``times`` (round(r)/1 or 1/round(1/r)); if only
    one is given, the other is 1. Times before t0 or after the last grid sample take the
    end value. Returns (len(times),) or (len(times), C)."""

@final
class Resampler:
    """Streaming resampler: ``process`` blocks of any length, then ``finish``. The
    concatenated outputs equal ``resample`` of the concatenated input (bit for bit);
    the state kept between blocks is bounded by the filter length."""

    def __new__(
        cls,
        channels: int,
        up: int,
        down: int,
        *,
        atten_db: float = 80.0,
        transition: float = 0.2,
    ) -> Resampler: ...
    def process(self, block: _Sig) -> npt.NDArray[np.float64]:
        """Feed a (n, channels) block (or (n,) when channels == 1); returns the
        (m, channels) outputs it completes (m may be 0)."""
    def finish(self) -> npt.NDArray[np.float64]:
        """Extend past the last sample, return the remaining (m, channels) outputs, and
        reset for a new stream."""
    def reset(self) -> None:
        """Drop the stream state without producing the remaining outputs."""
    @property
    def channels(self) -> int: ...
    @property
    def up(self) -> int:
        """Reduced interpolation factor."""
    @property
    def down(self) -> int:
        """Reduced decimation factor."""
    @property
    def taps(self) -> npt.NDArray[np.float64]:
        """Prototype lowpass at rate up*fs_in: odd length, symmetric, sum ``up``."""
    @property
    def samples_in(self) -> int: ...
    @property
    def samples_out(self) -> int: ...

# --- resample (end)

# --- track (begin)
__all__ += ["TrackStepper"]

@final
class TrackStepper:
    """e2t's tracking step: the next step's activations as the QP variable, bounded by
    what one step of MuJoCo's activation dynamics can reach, and the control found by
    inverting those dynamics exactly. Same constructor arguments as `TendonStepper`;
    effort >= 0 weights ``|a|^2``."""

    def __new__(
        cls,
        lengthrange: _F,
        acc0: _F,
        gainprm: _F,
        biasprm: _F,
        dynprm: _F,
        dt: float,
        solver: str = "newton",
        effort: float = 0.0,
    ) -> TrackStepper: ...
    def initial(self, qfrc: _F, moment: _F, length: _F, velocity: _F) -> tuple[_A, str, int]:
        """Activations in [0, 1] whose force best gives qfrc: ``(act, status, iterations)``."""
    def step(
        self, qfrc: _F, moment: _F, length: _F, velocity: _F, act: _F
    ) -> tuple[_A, _A, str, int]:
        """One frame: ``(ctrl, act_next, status, iterations)``."""
    def frame(
        self,
        c: npt.NDArray[np.float64],
        kp: float,
        kd: float,
        qpos: npt.NDArray[np.float64],
        qvel: npt.NDArray[np.float64],
        mass: npt.NDArray[np.float64],
        damping: npt.NDArray[np.float64],
        qfrc_bias: npt.NDArray[np.float64],
        qfrc_passive: npt.NDArray[np.float64],
        moment: npt.NDArray[np.float64],
        rownnz: npt.NDArray[np.int32],
        rowadr: npt.NDArray[np.int32],
        colind: npt.NDArray[np.int32],
        length: npt.NDArray[np.float64],
        velocity: npt.NDArray[np.float64],
        act: npt.NDArray[np.float64],
        ctrl: npt.NDArray[np.float64],
        act_next: npt.NDArray[np.float64],
    ) -> tuple[str, int]:
        """One frame from MjData's raw arrays (qacc = c - kp qpos - kd qvel; the joint
        force of the discrete step; the sparse moments densified); writes ctrl and
        act_next in place and returns ``(status, iterations)``."""
    def reset(self) -> None:
        """Drops the warm start."""
    def set_weights(self, weights: Sequence[float]) -> None:
        """Per-joint weights of the force fit (nv values, finite, >= 0; empty: all 1)."""
    @property
    def weights(self) -> list[float]: ...
    @property
    def nu(self) -> int: ...

# --- track (end)

# --- condition (begin)
__all__ += ["hampel", "lowpass_zero_phase", "lowpass_gain", "white_noise_std"]

def hampel(x: _F, half: int, threshold: float, floor: float = 0.0) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint64]]:
    """Hampel outlier rejection of a (frames, channels) run: ``(cleaned copy, replaced per channel)``."""

def lowpass_zero_phase(x: _F, cutoff_hz: float, rate_hz: float, order: int = 4) -> npt.NDArray[np.float64]:
    """Zero-phase Butterworth low-pass of a (frames, channels) run (odd-reflected ends, steady start)."""

def lowpass_gain(freqs: Sequence[float], cutoff_hz: float, rate_hz: float, order: int = 4) -> npt.NDArray[np.float64]:
    """The zero-phase response of `lowpass_zero_phase` at each frequency (Hz)."""

def white_noise_std(x: _F) -> npt.NDArray[np.float64]:
    """Per channel, the std of white noise on a (frames, channels) run, from second differences."""

# --- condition (end)

# --- window (begin)
__all__ += ["runs_of", "window_index"]

def window_index(
    lengths: npt.NDArray[np.int64],
    run_session: npt.NDArray[np.int64],
    run_start: npt.NDArray[np.int64],
    run_len: npt.NDArray[np.int64],
    window: int,
    stride: int,
    *,
    pad_left: int = 0,
    pad_right: int = 0,
    jitter: bool = False,
    require_valid: bool = True,
    seed: int = 0,
    epoch: int = 0,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """The loaders' windows ``(session, start)``: cores inside valid runs (or tiling the
    session without ``require_valid``), padding inside the session, jittered first
    offsets deterministic in ``(seed, epoch)``."""

def runs_of(mask: npt.NDArray[np.bool_]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Valid runs of a boolean mask: ``(start, len)``."""

# --- window (end)

# --- blosc (begin)
# Decoding Blosc (c-blosc 1.x, Zarr v3's `blosc` codec) chunks for the loaders
# (e2t-core's blosc module). Chunks are any bytes-like object (bytes, a memoryview of an
# mmap); every buffer is validated before decoding; a bad one raises ValueError naming
# the task. The work runs with the GIL released.

__all__ += ["blosc_decompress_into", "blosc_gather"]

_Bytes = bytes | bytearray | memoryview  # any object with the buffer protocol

def blosc_gather(
    tasks: Sequence[tuple[_Bytes, int, int, int, int, int]],
    out: npt.NDArray[np.float32],
    *,
    threads: int = 1,
) -> None:
    """Rows ``r0..r1`` of channel-major float32 chunks into ``out`` (windows, channels,
    length), in place; a task is ``(chunk, rows, r0, r1, window, offset)``. Only the
    Blosc blocks holding the rows are decompressed."""

def blosc_decompress_into(
    tasks: Sequence[tuple[_Bytes, npt.NDArray[np.float32]]],
    *,
    threads: int = 1,
) -> None:
    """Whole chunks into float32 arrays of exactly their decompressed size, in place."""

# --- blosc (end)

# CRC32C (e2t-core's checksum module): Zarr v3's `crc32c` codec appends it, 4 bytes
# little-endian, to each chunk; the sharding codec to each shard index.

__all__ += ["crc32c"]

def crc32c(data: _Bytes | npt.NDArray[np.generic]) -> int:
    """CRC32C (Castagnoli) of a bytes-like object; hardware-accelerated, GIL released."""
