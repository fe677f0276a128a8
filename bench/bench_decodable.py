"""How much of the targets a store's sEMG carries: a classical decoder as a yardstick.

For each test group of a store: the training split's per-channel mean (the benchmark's
reference row) against ridge regression from sEMG envelope features to the muscle
controls (RMSE) and to the joint angles (mean absolute error, degrees), fitted on the
training split. The features at each 500 Hz frame: the log of the mean square of each
of the 16 channels over the last 10, 25, 50, 100, 200, 400 and 800 ms (112 features,
causal). Frames count where the tendon frame is valid and the pose has no IK failure,
from 800 ms into each session on. A network that does not beat this row has not learnt
what a linear read-out of the EMG's amplitude gives; a row at or above the mean row says
the amplitude carries little of that target.

The last columns fit the same ridge from the store's muscle controls (the tendon -> pose
task's input) to the pose: the log of each control's mean over the same trailing
windows (39 x 7 features). In `e2t synth` data the EMG's amplitude is a noisy mixture
of the muscle activations, so this row says how much of the pose the controls
themselves carry to a linear read-out, the level the sEMG row sits under.

    python bench/bench_decodable.py STORE [--lam 10] [--max-ms 800]

`--max-ms` keeps only the windows up to that length: what a decoder that reads that
much EMG (its left context) could get from the amplitude.

Prints a markdown table (docs/notes/synthetic-anatomy.md holds them).
"""

from __future__ import annotations

import argparse

import numpy as np

from e2t.store import open_store

WINDOWS_MS = (10, 25, 50, 100, 200, 400, 800)
FACTOR = 4  # 2 kHz samples per tendon frame


def features(emg: np.ndarray) -> np.ndarray:
    """(T, 16) sEMG at 2 kHz -> (ceil(T / 4), 16 x len(WINDOWS_MS)) log mean squares
    over the trailing windows ending at each frame's sample."""
    x2 = np.asarray(emg, dtype=np.float64) ** 2
    c = np.vstack([np.zeros((1, x2.shape[1])), np.cumsum(x2, axis=0)])
    idx = np.arange(0, len(x2), FACTOR)
    out = []
    for ms in WINDOWS_MS:
        w = 2 * ms
        lo = np.maximum(idx + 1 - w, 0)
        out.append(np.log((c[idx + 1] - c[lo]) / (idx + 1 - lo)[:, None] + 1e-12))
    return np.hstack(out)


def control_features(ctrl: np.ndarray) -> np.ndarray:
    """(F, 39) controls at 500 Hz -> (F, 39 x len(WINDOWS_MS)) logs of their means over
    the trailing windows ending at each frame (the frame itself included), over the
    window's frames that have controls (NaN where none has)."""
    x = np.asarray(ctrl, dtype=np.float64)
    ok = np.isfinite(x).all(axis=1)
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(np.where(ok[:, None], x, 0.0), axis=0)])
    n = np.concatenate([[0], np.cumsum(ok)])
    idx = np.arange(len(x))
    out = []
    with np.errstate(invalid="ignore", divide="ignore"):
        for ms in WINDOWS_MS:
            w = max(1, 2 * ms // FACTOR)
            lo = np.maximum(idx + 1 - w, 0)
            cnt = (n[idx + 1] - n[lo]).astype(np.float64)
            out.append(np.log((c[idx + 1] - c[lo]) / np.where(cnt > 0, cnt, np.nan)[:, None] + 1e-3))
    return np.hstack(out)


def frames(store, split: str, generalization: str | None = None):
    """Features, controls and joint angles of the usable frames of a split / group, and
    the controls' own features (`control_features`)."""
    X, C, P, XC = [], [], [], []
    skip = 2 * WINDOWS_MS[-1] // FACTOR
    for name in store.sessions(split, generalization):
        d = store.session(name).read()
        f = features(d["emg"])
        ctrl, valid = d["tendon_ctrl"], d["tendon_valid"]
        pose, ik = d["joint_angles"][::FACTOR], d["ik_valid"][::FACTOR]
        k = min(len(f), len(ctrl), len(pose))
        m = valid[:k] & ik[:k]
        m[:skip] = False
        X.append(f[:k][m])
        C.append(ctrl[:k][m].astype(np.float64))
        P.append(pose[:k][m].astype(np.float64))
        XC.append(control_features(ctrl[:k])[m])
    return np.vstack(X), np.vstack(C), np.vstack(P), np.vstack(XC)


class Ridge:
    def __init__(self, X: np.ndarray, Y: np.ndarray, lam: float):
        self.mu, self.sd = X.mean(0), X.std(0) + 1e-12
        Z = self._z(X)
        self.W = np.linalg.solve(Z.T @ Z + lam * np.eye(Z.shape[1]), Z.T @ Y)

    def _z(self, X):
        return np.hstack([(X - self.mu) / self.sd, np.ones((len(X), 1))])

    def __call__(self, X):
        return self._z(X) @ self.W


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store")
    ap.add_argument("--lam", type=float, default=10.0, help="ridge penalty on the standardised features (default 10)")
    ap.add_argument("--max-ms", type=int, default=WINDOWS_MS[-1], help=f"use only the trailing windows up to this length (ms; of {', '.join(map(str, WINDOWS_MS))})")
    args = ap.parse_args()
    keep = np.array([ms <= args.max_ms for ms in WINDOWS_MS])
    if not keep.any():
        ap.error(f"--max-ms {args.max_ms}: no window is that short (the shortest is {WINDOWS_MS[0]} ms)")
    st = open_store(args.store)

    def cols(A):  # the kept windows' blocks of columns
        return A[:, np.repeat(keep, A.shape[1] // len(WINDOWS_MS))]

    def frames_kept(split, g=None):
        X, C, P, XC = frames(st, split, g)
        return cols(X), C, P, cols(XC)

    X, C, P, XC = frames_kept("train")
    rc, rp, rcp = Ridge(X, C, args.lam), Ridge(X, P, args.lam), Ridge(XC, P, args.lam)
    cm, pm = C.mean(0), P.mean(0)
    print(f"{args.store}: {len(X):,} training frames, {X.shape[1]} sEMG features, {XC.shape[1]} control features (windows up to {args.max_ms} ms)\n")
    print("| test group | controls RMSE: mean row | ridge | ratio | pose error (deg): mean row | ridge | ratio | pose from the controls: ridge | ratio |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for g in ("user", "stage", "user_stage"):
        if not st.sessions("test", g):
            continue
        Xg, Cg, Pg, XCg = frames_kept("test", g)
        c0 = np.sqrt(((Cg - cm) ** 2).mean())
        c1 = np.sqrt(((Cg - np.clip(rc(Xg), 0.0, 1.0)) ** 2).mean())
        p0 = np.degrees(np.abs(Pg - pm).mean())
        p1 = np.degrees(np.abs(Pg - rp(Xg)).mean())
        p2 = np.degrees(np.abs(Pg - rcp(XCg)).mean())
        print(f"| {g} | {c0:.4f} | {c1:.4f} | {c1 / c0:.2f} | {p0:.2f} | {p1:.2f} | {p1 / p0:.2f} | {p2:.2f} | {p2 / p0:.2f} |")


if __name__ == "__main__":
    main()
