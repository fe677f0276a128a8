"""The MyoHand model (from myo-sim) and the emg2pose <-> MyoHand joint mapping.

The model is loaded once per process (`load_model`) and copied from there. The joint
mapping is data (`data/joint_map.json`, calibrated by `e2t calibrate-joints`, see
docs/joint-map.md): per emg2pose joint, the MyoHand joint name, its coefficients and an
offset, with ``q_myohand = A q_emg2pose + b``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import platform
import threading
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

import e2t.dataformat as dataformat
from e2t.errors import ModelError

# emg2pose's (e2t.dataformat, below every stage), here too for the hand's users
JOINT_NAMES, EMG_CHANNELS, SAMPLE_RATE = dataformat.JOINT_NAMES, dataformat.EMG_CHANNELS, dataformat.SAMPLE_RATE

THUMB_JOINTS: tuple[int, ...] = (0, 1, 2, 3)


@functools.cache
def load_model(hand: str = "right"):  # -> mujoco.MjModel
    """MyoHand from myo-sim (the right hand, or its mirror image the left hand),
    compiled once per process. Do not modify it: take ``copy.copy``."""
    import myo_sim

    if hand not in ("right", "left"):
        raise ValueError(f"hand must be 'right' or 'left', got {hand!r}")
    with myo_sim_build():
        if hand == "right":
            model, _ = myo_sim.load("myohand")
        else:
            model = myo_sim.FRAGMENT_SPEC_BUILDERS["myohand_l"]().compile()
    check_model_digest(model, hand)
    return model


def _rotate_by_inverse_quaternion(quaternion: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """R(q)^T v, as myo-sim's own function computes it, but by MuJoCo's
    `mju_mulMatTVec3` (compiled C in one fixed order) instead of numpy's ``@``, which
    calls BLAS's dgemv, whose rounding depends on the CPU's kernel."""
    import mujoco

    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quaternion, dtype=np.float64))
    out = np.zeros(3)
    mujoco.mju_mulMatTVec3(out, mat, np.ascontiguousarray(vector, dtype=np.float64))
    return out


_BUILD_LOCK = threading.Lock()


@contextlib.contextmanager
def myo_sim_build():
    """The one place e2t lets myo-sim build MyoHand (`load_model`, `e2t.tendon.simulate`'s
    spec). While it runs: MuJoCo's known C warning is held back, and myo-sim's one BLAS
    product (``rotate_by_inverse_quaternion`` in ``myo_sim.build.hand``, a 3 x 3 matrix
    times a vector when it bakes the preview pose into the bodies' positions) is computed
    by `_rotate_by_inverse_quaternion` instead. Without that, MyoHand's body positions
    moved by a few ulps with OpenBLAS's kernel (SkylakeX on AVX-512 CPUs, Haswell on AVX2
    ones), and so did every store (docs/distributed.md, "The same bits everywhere").
    Nothing in site-packages is changed: the module's name is rebound for the duration of
    the build, under a lock, and restored after it."""
    from myo_sim.build import hand as _hand

    with _BUILD_LOCK, warnings.catch_warnings(), _without_c_warning(_SPEC_WARNING):
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        before = getattr(_hand, "rotate_by_inverse_quaternion", None)
        if before is None:
            raise ModelError(
                f"myo-sim {_version('myo-sim')} has no myo_sim.build.hand.rotate_by_inverse_quaternion: "
                "e2t cannot build MyoHand the same on every CPU with it; install myo-sim 0.2.4 (pyproject.toml's pin)"
            )
        _hand.rotate_by_inverse_quaternion = _rotate_by_inverse_quaternion
        try:
            yield
        finally:
            _hand.rotate_by_inverse_quaternion = before


def model_digest(model) -> str:
    """SHA-256 of the compiled model: every numeric array of the MjModel (by name, with
    its dtype and shape), its names, and its options and statistics. Two models with the
    same digest simulate the same, bit for bit, on the same CPU kind. Where the mesh and
    texture files were read from (``paths``, ``*_pathadr``: the install's folder) is
    left out."""
    h = hashlib.sha256()

    def add(name: str, v) -> None:
        v = np.ascontiguousarray(v)
        h.update(f"{name}:{v.dtype.str}:{v.shape};".encode())
        h.update(v.tobytes())

    for k in sorted(dir(model)):
        if k.startswith("_") or k.endswith("_pathadr"):
            continue
        v = getattr(model, k, None)
        if isinstance(v, np.ndarray):
            add(k, v)
    add("names", np.frombuffer(bytes(model.names), dtype=np.uint8))
    for part in ("opt", "stat"):
        struct = getattr(model, part)
        for k in sorted(dir(struct)):
            v = getattr(struct, k, None)
            if not k.startswith("_") and isinstance(v, (int, float, np.ndarray)):
                add(f"{part}.{k}", np.asarray(v))
    return h.hexdigest()


def _model_digest_key(hand: str) -> str:
    import mujoco

    return f"{platform.machine()}/mujoco-{mujoco.__version__}/myo_sim-{_version('myo-sim')}/{hand}"


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def known_model_digests() -> dict[str, str]:
    """The committed digests (`data/model_digests.json`) of MyoHand as e2t builds it,
    by ``machine/mujoco-V/myo_sim-V/hand``. Regenerated by ``tests/golden/regenerate.py``
    (only when a new MuJoCo or myo-sim is taken, on purpose; docs/distributed.md)."""
    return json.loads(resources.files("e2t.hand").joinpath("data/model_digests.json").read_text())["digests"]


def check_model_digest(model, hand: str) -> str:
    """`model`'s digest, checked against the committed one for this machine kind and
    these library versions, where there is one: a different model would give other
    stores, so it is refused (`ModelError`) rather than used. Versions with no
    committed digest are not checked (the digest is still recorded in each store)."""

    got = model_digest(model)
    want = known_model_digests().get(_model_digest_key(hand))
    if want is not None and got != want and not os.environ.get("E2T_ALLOW_OTHER_MODEL"):
        raise ModelError(
            f"MyoHand ({hand} hand) built from myo-sim {_version('myo-sim')} with MuJoCo {_version('mujoco')}, numpy {np.__version__} "
            f"on {platform.machine()} has digest {got[:16]}..., not the committed {want[:16]}... (e2t/hand/data/model_digests.json): "
            "its stores would not be the bits of other machines. Please report it with this message; "
            "E2T_ALLOW_OTHER_MODEL=1 uses the model anyway"
        )
    return got


_SPEC_WARNING = "WARNING: Attaching a spec with an empty prefix"
"""MuJoCo's own C-level warning when myo-sim assembles MyoHand: harmless for e2t (it never
saves the model), printed by MuJoCo's C code on the process's stdout or stderr, where it breaks
progress bars. A Python warnings filter cannot catch it."""


def _c_fflush() -> None:
    import ctypes

    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to flush: nothing buffered there
        pass


def _c_stdout_unbuffered() -> None:
    """C's stdout unbuffered, so that what MuJoCo prints reaches file descriptor 1 at
    once (while it is held), not at the process's exit."""
    import ctypes

    try:
        libc = ctypes.CDLL(None)
        stdout = ctypes.c_void_p.in_dll(libc, "stdout")
        libc.setvbuf(stdout, None, 2, 0)  # _IONBF
    except (OSError, AttributeError, ValueError):
        pass


def _mujoco_log_file_off():
    """MuJoCo's default handler appends every warning to MUJOCO_LOG.TXT in the working
    directory (and prints it); while myo-sim builds MyoHand, its known warning goes to no
    file (the console copy is held back by `_without_c_warning`). Returns the function
    that restores MuJoCo's setting."""
    import mujoco

    if hasattr(mujoco, "MjLogConfig"):  # newer MuJoCo: the default handler's configuration
        cfg = mujoco.MjLogConfig.get()
        before = bool(cfg.logto_file)
        cfg.logto_file = False
        cfg.set()

        def restore():
            cfg = mujoco.MjLogConfig.get()
            cfg.logto_file = before
            cfg.set()

        return restore
    import sys

    prev = mujoco.get_mju_user_warning()  # older: a user handler replaces the file and the print
    mujoco.set_mju_user_warning(lambda msg: print(f"WARNING: {msg}", file=sys.stderr, flush=True))
    return lambda: mujoco.set_mju_user_warning(prev)


class _without_c_warning:
    """Hold file descriptors 1 and 2 while MuJoCo's C code runs, then write back what it
    printed on each except the lines starting with `prefix` (and the blank line after
    each). MuJoCo's default handler prints on stdout or stderr depending on the build."""

    def __init__(self, prefix: str):
        self.prefix = prefix

    def __enter__(self):
        import sys
        import tempfile

        sys.stdout.flush()
        sys.stderr.flush()
        _c_fflush()
        _c_stdout_unbuffered()
        self.held = []
        for fd in (1, 2):
            tmp = tempfile.TemporaryFile()
            saved = os.dup(fd)
            os.dup2(tmp.fileno(), fd)
            self.held.append((fd, saved, tmp))
        self.restore_log = _mujoco_log_file_off()
        return self

    def __exit__(self, *exc):
        import sys

        try:
            self.restore_log()
            sys.stdout.flush()
            sys.stderr.flush()
            _c_fflush()  # C's stdio buffers hold what MuJoCo printed until flushed
        finally:
            for fd, saved, _ in self.held:
                os.dup2(saved, fd)
                os.close(saved)
        for fd, _, tmp in self.held:
            tmp.seek(0)
            lines = tmp.read().decode(errors="replace").splitlines(keepends=True)
            tmp.close()
            kept, skip_blank = [], False
            for line in lines:
                if line.startswith(self.prefix):
                    skip_blank = True
                    continue
                if skip_blank and not line.strip():
                    skip_blank = False
                    continue
                skip_blank = False
                kept.append(line)
            if kept:
                stream = sys.stdout if fd == 1 else sys.stderr
                stream.write("".join(kept))
                stream.flush()
        return False


def model_versions() -> dict[str, str]:
    """Versions of everything that decides the model's behaviour."""
    import mujoco
    import myo_sim

    return {"mujoco": mujoco.__version__, "myo_sim": myo_sim.__version__, "model": "myohand"}


def _apply(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``x @ M.T`` for (..., n) `x`, summed in one fixed order by elementwise operations
    (column 0 first), not by BLAS: a BLAS product's rounding depends on the CPU's kernel,
    the thread count and the row's place in the matrix, and the tendon loop tracks these
    values (docs/distributed.md, "The same bits everywhere"). M's zeros are skipped
    (adding an exact 0 changes no sum); rows of `x` with NaN or inf take every term, as a
    dense product would (0 * NaN is NaN)."""
    x2 = x.reshape(-1, x.shape[-1])
    xt = np.ascontiguousarray(x2.T)
    out = np.zeros((M.shape[0], len(x2)))
    with np.errstate(invalid="ignore"):  # inf - inf, 0 * inf: NaN, as BLAS gives it, quietly
        for i in range(M.shape[0]):
            for j in np.flatnonzero(M[i]):
                out[i] += M[i, j] * xt[j]
        bad = np.flatnonzero(~np.isfinite(x2).all(axis=1))
        if len(bad):
            dense = np.zeros((M.shape[0], len(bad)))
            for j in range(M.shape[1]):
                dense += M[:, j, None] * xt[j, bad]
            out[:, bad] = dense
    return np.ascontiguousarray(out.T).reshape(*x.shape[:-1], M.shape[0])


def _inverse(A: np.ndarray) -> np.ndarray:
    """A's inverse by Gauss-Jordan elimination with partial pivoting in elementwise float64
    operations (the same bits on every CPU, unlike LAPACK's kernels)."""
    n = len(A)
    m = np.hstack([np.array(A, dtype=np.float64), np.eye(n)])
    for c in range(n):
        p = c + int(np.argmax(np.abs(m[c:, c])))
        if m[p, c] == 0:
            raise ValueError("joint map: A must be invertible")
        if p != c:
            m[[c, p]] = m[[p, c]]
        m[c] = m[c] / m[c, c]
        for r in range(n):
            if r != c and m[r, c] != 0:
                m[r] = m[r] - m[r, c] * m[c]
    return np.ascontiguousarray(m[:, n:])


@dataclass(frozen=True, eq=False)
class JointMap:
    """emg2pose joint order -> MyoHand qpos, as data: ``q_myohand = A q_emg2pose + b``.

    `A` is 20 x 20 and block-structured (a joint's MyoHand value depends on its own
    emg2pose angle and, where the map says so, on others of the same digit, e.g. the
    thumb's two CMC angles). `to_emg2pose` is the exact inverse. `name` says where the
    map came from (``calibrated``, ``identity`` or a file); `calibration` holds the
    provenance and residuals of a calibrated map (see docs/joint-map.md)."""

    emg2pose: tuple[str, ...]
    myohand: tuple[str, ...]
    A: np.ndarray  # (20, 20)
    b: np.ndarray  # (20,)
    held_at_zero: tuple[str, ...]
    name: str = "custom"
    calibration: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        A = np.array(self.A, dtype=np.float64)
        b = np.array(self.b, dtype=np.float64)
        if A.shape != (20, 20) or b.shape != (20,):
            raise ValueError(f"joint map: A must be 20 x 20 and b of length 20, got {A.shape} and {b.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
            raise ValueError("joint map: A and b must be finite")
        cond = np.linalg.cond(A)
        if not np.isfinite(cond) or cond > 1e8:
            raise ValueError(f"joint map: A must be invertible (condition number {cond:.3g})")
        A.setflags(write=False)
        b.setflags(write=False)
        inv = _inverse(A)
        inv.setflags(write=False)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "_inv", inv)

    # -- construction ------------------------------------------------------

    @classmethod
    def default(cls) -> JointMap:
        """The shipped map: the calibrated one (`data/joint_map.json`)."""
        return _default_map()

    @classmethod
    def identity(cls) -> JointMap:
        """By name, sign +1, offset 0: what the paper's public code does."""
        base = _default_map()
        return cls(base.emg2pose, base.myohand, np.eye(20), np.zeros(20), base.held_at_zero, name="identity")

    @classmethod
    def named(cls, spec: str | os.PathLike | JointMap | None) -> JointMap:
        """``calibrated`` (the default), ``identity``, or a joint-map JSON file."""
        if isinstance(spec, JointMap):
            return spec
        if spec is None or str(spec) in ("calibrated", "default"):
            return _default_map()
        if str(spec) == "identity":
            return cls.identity()
        return cls.from_file(spec)

    def record(self) -> dict:
        """What a conversion stores of the map: its name and content digest."""
        return {"name": self.name, "digest": self.digest()}

    @classmethod
    def from_record(cls, record: dict) -> JointMap:
        """The map a `record` names, checked against its digest."""
        from e2t.errors import E2TError

        jm = cls.named(record["name"])
        if jm.digest() != record["digest"]:
            raise E2TError(f"joint map {record['name']!r}: its content (digest {jm.digest()}) is not the one recorded ({record['digest']})")
        return jm

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> JointMap:
        """A map from a JSON file written by `e2t calibrate-joints` (or the older per-joint sign/offset form)."""
        from e2t.errors import E2TError

        p = Path(path)
        try:
            doc = json.loads(p.read_text())
        except FileNotFoundError:
            raise E2TError(f"{p}: no such joint-map file (use 'calibrated', 'identity' or a JSON file)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise E2TError(f"{p}: not a readable joint-map JSON file ({e})") from None
        try:
            jm = cls.from_dict(doc)
        except (ValueError, KeyError, TypeError) as e:
            raise E2TError(f"{p}: not a joint map: {e}") from None
        if jm.name in ("custom", "calibrated", "identity"):
            object.__setattr__(jm, "name", str(p.resolve()))
        return jm

    @classmethod
    def from_dict(cls, doc: dict) -> JointMap:
        """From `to_dict`'s form (per joint ``coefficients`` {emg2pose joint: a} and
        ``offset``), or the older form (per joint ``sign`` and ``offset``)."""
        if not isinstance(doc, dict) or not isinstance(doc.get("joints"), list):
            raise ValueError("a joint map is a JSON object with a 'joints' list")
        rows = doc["joints"]
        names = tuple(r["emg2pose"] for r in rows)
        if names != JOINT_NAMES:
            raise ValueError(f"joint map must list the 20 emg2pose joints in order {JOINT_NAMES}, got {names}")
        col = {n: i for i, n in enumerate(JOINT_NAMES)}
        A = np.zeros((20, 20))
        for i, r in enumerate(rows):
            if "coefficients" in r:
                for n, a in r["coefficients"].items():
                    if n not in col:
                        raise ValueError(f"joint map: {names[i]}: unknown emg2pose joint {n!r} in coefficients")
                    A[i, col[n]] = float(a)
            else:
                A[i, i] = float(r.get("sign", 1.0))
            if A[i, i] == 0:
                raise ValueError(f"joint map: {names[i]}: its own coefficient (sign) must be non-zero")
        return cls(
            emg2pose=names,
            myohand=tuple(r["myohand"] for r in rows),
            A=A,
            b=np.array([float(r.get("offset", 0.0)) for r in rows]),
            held_at_zero=tuple(doc.get("held_at_zero", ())),
            name=str(doc.get("name", "custom")),
            calibration=dict(doc.get("calibration", {})),
        )

    def to_dict(self, provenance: bool = True) -> dict:
        """The JSON form; ``provenance=False`` leaves out `calibration` (the numbers only)."""
        doc: dict = {
            "_doc": "emg2pose joint angles -> MyoHand joint values (radians): q_myohand[i] = sum_j coefficients[j] * q_emg2pose[j] + offset, per row. The MyoHand joints in held_at_zero (the wrist) are not in emg2pose and are held at 0. See docs/joint-map.md.",
            "name": self.name,
        }
        doc["joints"] = [
            {
                "emg2pose": e,
                "myohand": m,
                "coefficients": {JOINT_NAMES[j]: float(self.A[i, j]) for j in np.flatnonzero(self.A[i])},
                "offset": float(self.b[i]),
            }
            for i, (e, m) in enumerate(zip(self.emg2pose, self.myohand))
        ]
        doc["held_at_zero"] = list(self.held_at_zero)
        if provenance and self.calibration:
            doc["calibration"] = self.calibration
        return doc

    def digest(self) -> str:
        """sha256 (16 hex digits) of the map's numbers and names (not its provenance):
        what decides a conversion's result."""
        doc = {"emg2pose": list(self.emg2pose), "myohand": list(self.myohand), "A": self.A.tolist(), "b": self.b.tolist(), "held_at_zero": list(self.held_at_zero)}
        return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]

    def __eq__(self, other) -> bool:
        return isinstance(other, JointMap) and self.digest() == other.digest()

    def __hash__(self) -> int:
        return hash(self.digest())

    # -- use ---------------------------------------------------------------

    @property
    def sign(self) -> np.ndarray:
        """The diagonal of A (the per-joint sign and scale)."""
        return np.diag(self.A).copy()

    @property
    def offset(self) -> np.ndarray:
        """The offsets b of `q_myohand = A q_emg2pose + b` (radians, a copy)."""
        return self.b.copy()

    def qpos_index(self, model) -> np.ndarray:
        """qpos address of each mapped MyoHand joint (by name, never by position)."""
        return self._qpos_index(model, "jnt_qposadr")

    def joint_ids(self, model) -> np.ndarray:
        """MuJoCo joint id of each mapped MyoHand joint."""
        return self._qpos_index(model, None)

    def _qpos_index(self, model, attr: str | None) -> np.ndarray:
        import mujoco

        idx = []
        left = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, self.myohand[0]) < 0
        for name in self.myohand:
            if left and name.endswith("_r"):  # the left MyoHand names its joints *_l
                name = name[:-2] + "_l"
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ValueError(f"joint map: MyoHand has no joint named {name!r}")
            idx.append(jid if attr is None else getattr(model, attr)[jid])
        return np.asarray(idx, dtype=np.intp)

    def to_myohand(self, angles: np.ndarray) -> np.ndarray:
        """(..., 20) emg2pose angles -> (..., 20) MyoHand joint values (same order)."""
        return _apply(self.A, np.asarray(angles, dtype=np.float64)) + self.b

    def qpos(self, model, angles: np.ndarray) -> np.ndarray:
        """(..., 20) emg2pose angles -> (..., nq) MyoHand positions: `model.qpos0` with
        the mapped joints set and clipped to their ranges (the wrist at 0, as in the
        tendon computation); a row with a non-finite angle is the rest pose."""
        a = np.asarray(angles, dtype=np.float64)
        q = self.to_myohand(a.reshape(-1, 20))
        out = np.tile(np.asarray(model.qpos0, dtype=np.float64), (len(q), 1))
        idx = self.qpos_index(model)
        jnt = self.joint_ids(model)
        ok = np.all(np.isfinite(q), axis=1)
        out[np.ix_(ok, idx)] = np.clip(q[ok], model.jnt_range[jnt, 0], model.jnt_range[jnt, 1])
        return out.reshape(*a.shape[:-1], out.shape[-1])

    def to_emg2pose(self, q: np.ndarray) -> np.ndarray:
        """(..., 20) MyoHand joint values (mapped order) -> emg2pose angles (the exact inverse)."""
        return _apply(self._inv, np.asarray(q, dtype=np.float64) - self.b)

    def out_of_range(self, angles: np.ndarray, ranges: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """(..., 20) emg2pose angles and (20, 2) MyoHand ranges (mapped order) -> (20,)
        share of the frames whose mapped value lies more than `tol` outside the range.
        Frames with a non-finite angle are not counted."""
        q = self.to_myohand(np.asarray(angles, dtype=np.float64).reshape(-1, 20))
        ok = np.all(np.isfinite(q), axis=1)
        q = q[ok]
        if len(q) == 0:
            return np.zeros(20)
        r = np.asarray(ranges, dtype=np.float64)
        return np.mean((q < r[:, 0] - tol) | (q > r[:, 1] + tol), axis=0)


def body_id(model, stem: str) -> int:
    """The id of MyoHand's body `stem` (``ulna``, ``lunate``, ...) in the right hand
    (``<stem>_r``) or the left (``<stem>_l``). Raises ModelError if it has none."""
    import mujoco

    for suffix in ("_r", "_l", ""):
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, stem + suffix)
        if b >= 0:
            return b
    raise ModelError(f"MyoHand has no body named {stem}_r or {stem}_l")


def subtree(model, root: int) -> np.ndarray:
    """(nbody,) bool: the bodies at or below `root`."""
    inside = np.zeros(model.nbody, dtype=bool)
    for b in range(model.nbody):  # parents come before children in MuJoCo's body order
        inside[b] = b == root or (b > 0 and inside[model.body_parentid[b]])
    return inside


@functools.cache
def _default_map() -> JointMap:
    text = resources.files("e2t.hand").joinpath("data/joint_map.json").read_text()
    return JointMap.from_dict(json.loads(text))
