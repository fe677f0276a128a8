"""Pictures of the data, with matplotlib: one session's figure, and a store's summary.

- `session_figure(data, ...)`: the EMG channels, reference vs achieved joint angles per
  finger, the 39 tendon controls as a heat map and the most active few as traces, the
  frames that were not simulated shaded, and the session's fidelity in the title.
  `data` is the dict `StoredSession.read` returns; `session_data(session, result)` makes
  the same dict from an `e2t.Session` and its `TendonResult`, without a store.
- `summary_figure(manifest)`: fidelity distributions across the sessions of a store,
  by split and test group, and per joint.
- `add_commands(subparsers)`: the ``e2t plot`` and ``e2t render`` commands.

Figures are drawn on matplotlib's Agg canvas (no pyplot, no global backend change).
docs/pictures.md shows them.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from e2t.errors import PlotError
from e2t.hand.myohand import JOINT_NAMES, SAMPLE_RATE
from e2t.store.session_window import check_window, resolve_session

FINGERS: tuple[str, ...] = ("THUMB", "INDEX", "MIDDLE", "RING", "PINKY")
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
GROUPS: tuple[tuple[str, str | None, str], ...] = (
    ("train", None, "train"),
    ("val", None, "val"),
    ("test", "user", "test: user"),
    ("test", "stage", "test: stage"),
    ("test", "user_stage", "test: user+stage"),
)
"""(split, generalization, label) of the summary's groups, in order."""

_SEP = " \u00b7 "
_SHADE = "0.86"  # not simulated (IK failure or too short a run): the same grey everywhere
_JOINT_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")


def _figure_class():
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise PlotError("e2t plot", "needs matplotlib: pip install 'e2t[plot]'") from None
    return Figure


# ---------------------------------------------------------------------------
# data


def session_data(session, result) -> dict[str, np.ndarray]:
    """The dict `StoredSession.read` returns, from an `e2t.Session` and its
    `e2t.TendonResult` (frame k of the result at the session's sample 4k)."""
    r_valid = np.asarray(result.valid, dtype=bool)

    def nan_outside(x):
        y = np.array(x, dtype=np.float32, copy=True)
        y[~r_valid] = np.nan
        return y

    return {
        "time": np.asarray(session.time, dtype=np.float64),
        "emg": np.asarray(session.emg),
        "joint_angles": np.asarray(session.joint_angles),
        "ik_valid": np.asarray(session.ik_valid, dtype=bool),
        "tendon_time": np.asarray(result.time, dtype=np.float64),
        "tendon_ctrl": nan_outside(result.ctrl),
        "tendon_act": nan_outside(result.act),
        "tendon_joint_angles": nan_outside(result.joint_angles),
        "tendon_status": np.asarray(result.status),
        "tendon_valid": r_valid,
        "offset": np.int64(getattr(session, "offset", 0)),
        "tendon_offset": np.int64(0),
    }


def session_info(session, result=None) -> dict[str, Any]:
    """Title fields of a Session (and result): as the store's manifest row names them."""
    m = session.meta
    info = {"filename": m.filename, "user": m.user, "stage": m.stage, "side": m.side, "duration_s": len(session.time) / SAMPLE_RATE}
    if result is not None:
        info["param_preset"] = getattr(result.params, "preset", None)
    return info


def seconds_axes(data: dict) -> tuple[np.ndarray, np.ndarray]:
    """Seconds from the session's first sample of the source samples and of the model
    frames in `data`."""
    time = np.asarray(data["time"], dtype=np.float64)
    ttime = np.asarray(data["tendon_time"], dtype=np.float64)
    if len(time) == 0:
        return time, ttime
    off = float(data.get("offset", 0)) / SAMPLE_RATE
    return off + (time - time[0]), off + (ttime - time[0])


def invalid_spans(t: np.ndarray, valid: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) seconds of each run of frames where `valid` is False, each frame
    covering half a frame interval either side."""
    valid = np.asarray(valid, dtype=bool)
    if len(t) == 0 or valid.all():
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0 / 500.0
    bad = np.concatenate([[False], ~valid, [False]]).astype(np.int8)
    starts, ends = np.flatnonzero(np.diff(bad) == 1), np.flatnonzero(np.diff(bad) == -1)
    return [(float(t[a]) - dt / 2, float(t[b - 1]) + dt / 2) for a, b in zip(starts, ends)]


def _envelope(t: np.ndarray, y: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Min and max of y in `bins` consecutive slices of the samples, every sample in one
    (slices of n // bins or n // bins + 1 samples), at each slice's mean time; for
    series longer than the picture is wide."""
    n = len(t)
    bins = max(1, min(int(bins), n))
    starts = np.linspace(0, n, bins + 1).astype(np.int64)[:-1]
    counts = np.diff(np.append(starts, n))
    tb = np.add.reduceat(np.asarray(t, dtype=np.float64), starts) / counts
    return tb, np.minimum.reduceat(y, starts, axis=0), np.maximum.reduceat(y, starts, axis=0)


def _fmt_deg(x: Any) -> str:
    if x is None or not isinstance(x, (int, float)) or not math.isfinite(x):
        return "n/a"
    return f"{x:.3g}\u00b0"


def _fmt_pct(x: Any) -> str:
    if x is None or not isinstance(x, (int, float)) or not math.isfinite(x):
        return "n/a"
    return f"{100 * x:.1f}%"


def fidelity_line(report: dict) -> str:
    """The fidelity numbers of a report, as one line."""
    rms = report.get("rms_deg") or {}
    worst = max(rms, key=lambda j: rms[j] if rms[j] is not None else -1) if rms else None
    parts = [
        f"tracking RMS: median over joints {_fmt_deg(report.get('rms_deg_median'))}",
        f"worst {_fmt_deg(report.get('rms_deg_max'))}" + (f" ({worst})" if worst else ""),
        f"worst thumb joint {_fmt_deg(report.get('thumb_rms_deg_max'))}",
        f"clipped {_fmt_pct(report.get('clipped_fraction'))}",
        f"simulated {_fmt_pct(report.get('valid_fraction'))}",
    ]
    if report.get("solves") is not None:
        parts.append(f"failed solves {report.get('failed_solves', 0)} of {report.get('solves')}")
    return _SEP.join(parts)


def _title(info: dict, report: dict, window: tuple[float, float] | None) -> str:
    name = info.get("filename") or info.get("name") or "session"
    bits = []
    for key, fmt in (("user", "user {}"), ("stage", "stage {}"), ("side", "{} hand")):
        if info.get(key):
            bits.append(fmt.format(info[key]))
    if info.get("split"):
        bits.append(info["split"] + (f" ({info['generalization']})" if info.get("generalization") else ""))
    preset = info.get("param_preset") or (report.get("params") or {}).get("preset")
    if preset:
        bits.append(f"preset {preset}")
    if window is not None:
        dur = info.get("duration_s")
        bits.append(f"{window[0]:.2f}\u2013{window[1]:.2f} s" + (f" of {dur:.1f} s" if isinstance(dur, (int, float)) else ""))
    return f"{name}\n{_SEP.join(bits)}\n{fidelity_line(report)}"


# ---------------------------------------------------------------------------
# one session


def session_figure(
    data: dict,
    *,
    report: dict | None = None,
    info: dict | None = None,
    channel_names: tuple[str, ...] | list[str] | None = None,
    muscle_names: tuple[str, ...] | list[str] | None = None,
    traces: int = 6,
    width_in: float = 15.0,
):
    """A matplotlib Figure of one session window (see the module docstring). `data`: as
    `StoredSession.read` returns (or `session_data`); `report`: the fidelity report (its
    numbers go in the title); `info`: title fields (the manifest row, or
    `session_info`)."""
    Figure = _figure_class()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    report, info = report or {}, info or {}
    t, tt = seconds_axes(data)
    if len(t) == 0:
        raise PlotError(info.get("filename", "session"), "nothing to plot (no samples in the window)")
    emg = np.asarray(data["emg"], dtype=np.float64)
    ref = np.degrees(np.asarray(data["joint_angles"], dtype=np.float64))
    ref[~np.asarray(data["ik_valid"], dtype=bool)] = np.nan  # IK failures are all-zero rows: not a pose
    ach = np.degrees(np.asarray(data["tendon_joint_angles"], dtype=np.float64))
    ctrl = np.asarray(data["tendon_ctrl"], dtype=np.float64)
    valid = np.asarray(data["tendon_valid"], dtype=bool)
    n_ch, n_mus = emg.shape[1], ctrl.shape[1]
    channel_names = list(channel_names or [f"emg{i:02d}" for i in range(n_ch)])
    muscle_names = list(muscle_names or [f"muscle {i}" for i in range(n_mus)])
    spans = invalid_spans(tt, valid) if len(tt) else []
    rms = report.get("rms_deg") or {}
    window = (float(t[0]), float(t[-1] + 1.0 / SAMPLE_RATE))
    xlim = window

    fig = Figure(figsize=(width_in, width_in * 0.95), dpi=100, layout="constrained")
    gs = fig.add_gridspec(4, 6, height_ratios=[3.0, 2.3, 4.4, 2.0], width_ratios=[1, 1, 1, 1, 1, 0.035])
    fig.suptitle(_title(info, report, window), fontsize=11, linespacing=1.5)

    def shade(ax):
        for a, b in spans:
            ax.axvspan(a, b, color=_SHADE, lw=0, zorder=0)

    # EMG: each channel scaled to its own range, stacked
    ax = fig.add_subplot(gs[0, :5])
    bins = 3000
    for i in range(n_ch):
        y = emg[:, i] - np.median(emg[:, i])
        scale = np.percentile(np.abs(y), 99.5) if len(y) else 1.0
        y = y / (2.2 * scale) if scale > 0 else y
        colour = "#2b4c7e" if i % 2 == 0 else "#7a3b69"
        if len(t) > 2 * bins:
            tb, lo, hi = _envelope(t, y, bins)
            ax.fill_between(tb, n_ch - 1 - i + lo, n_ch - 1 - i + hi, color=colour, lw=0)
        else:
            ax.plot(t, n_ch - 1 - i + y, color=colour, lw=0.5)
    shade(ax)
    ax.set_yticks(range(n_ch), channel_names[::-1], fontsize=7)
    ax.set_ylim(-0.8, n_ch - 0.2)
    ax.set_xlim(*xlim)
    ax.set_title("sEMG, 16 channels (each scaled to its own 99.5th percentile)", fontsize=9, loc="left")
    ax.tick_params(labelbottom=False)
    ax.legend(handles=[Patch(color=_SHADE, label="not simulated (IK failure)")], loc="upper right", fontsize=7, framealpha=0.9)
    top = ax

    # joint angles, per finger: reference (thick, pale) vs achieved (thin)
    for f, finger in enumerate(FINGERS):
        ax = fig.add_subplot(gs[1, f], sharex=top)
        joints = [j for j, name in enumerate(JOINT_NAMES) if name.startswith(finger)]
        handles = []
        for c, j in enumerate(joints):
            colour = _JOINT_COLOURS[c % len(_JOINT_COLOURS)]
            ax.plot(t, ref[:, j], color=colour, lw=3.0, alpha=0.3, solid_capstyle="butt")
            ax.plot(tt, ach[:, j], color=colour, lw=0.9)
            short = JOINT_NAMES[j][len(finger) + 1 :]
            handles.append(Line2D([], [], color=colour, lw=1.5, label=f"{short} {_fmt_deg(rms.get(JOINT_NAMES[j]))}"))
        if f == 0:
            handles += [Line2D([], [], color="0.4", lw=3.0, alpha=0.3, label="reference"), Line2D([], [], color="0.2", lw=0.9, label="achieved")]
            ax.set_ylabel("joint angle (deg)", fontsize=8)
        shade(ax)
        ax.set_title(f"{finger.title()} (legend: RMS error)", fontsize=9, loc="left")
        ax.legend(handles=handles, fontsize=6.5, loc="best", framealpha=0.85, handlelength=1.4, borderaxespad=0.3)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("s", fontsize=7, labelpad=0)

    # tendon controls as a heat map
    ax = fig.add_subplot(gs[2, :5], sharex=top)
    cax = fig.add_subplot(gs[2, 5])
    from matplotlib import colormaps

    cmap = colormaps["viridis"].with_extremes(bad=_SHADE)
    if len(tt):
        dt = float(np.median(np.diff(tt))) if len(tt) > 1 else 1.0 / 500.0
        img = ax.imshow(np.ma.masked_invalid(ctrl.T), aspect="auto", cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest" if len(tt) < 3000 else "antialiased",
                        extent=(tt[0] - dt / 2, tt[-1] + dt / 2, n_mus - 0.5, -0.5))  # fmt: skip
        cb = fig.colorbar(img, cax=cax)
        cb.set_label("control (0..1)", fontsize=8)
        cb.ax.tick_params(labelsize=7)
    ax.set_yticks(range(n_mus), muscle_names, fontsize=5.5)
    ax.set_xlim(*xlim)
    ax.set_title(f"tendon controls, {n_mus} MyoHand muscles (grey: not simulated)", fontsize=9, loc="left")
    ax.tick_params(labelbottom=False, axis="x")

    # a few traces: the muscles with the largest mean control
    ax = fig.add_subplot(gs[3, :5], sharex=top)
    with np.errstate(all="ignore"):
        mean = np.nanmean(np.where(valid[:, None], ctrl, np.nan), axis=0) if valid.any() else np.zeros(n_mus)
    order = np.argsort(-np.nan_to_num(mean, nan=-1.0))[: max(0, traces)]
    palette = ("#e6550d", "#3182bd", "#31a354", "#756bb1", "#d6616b", "#636363", "#8c6d31", "#17becf")
    for c, m in enumerate(order):
        ax.plot(tt, ctrl[:, m], lw=0.9, color=palette[c % len(palette)], label=muscle_names[m])
    shade(ax)
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlim(*xlim)
    ax.set_ylabel("control", fontsize=8)
    ax.set_xlabel("seconds from the start of the session", fontsize=8)
    ax.set_title(f"the {len(order)} muscles with the largest mean control", fontsize=9, loc="left")
    ax.legend(fontsize=7, ncol=max(1, len(order)), loc="upper right", framealpha=0.85)
    ax.tick_params(labelsize=7)
    return fig


def check_figure_path(out: str | os.PathLike) -> Path:
    """`out` as a Path, or a PlotError naming the problem: an image format (its suffix)
    e2t does not write, or a folder that does not exist."""
    out = Path(out)
    if out.suffix.lower() not in FIGURE_SUFFIXES:
        raise PlotError(str(out), f"unknown image format {out.suffix or '(no suffix)'!r} (the file name's suffix says it): use one of {', '.join(FIGURE_SUFFIXES)}")
    if not out.parent.is_dir():
        raise PlotError(str(out), "its folder does not exist")
    return out


def save_figure(fig, out: str | os.PathLike, *, dpi: int = 100) -> Path:
    """Write a figure (PNG, PDF or SVG by suffix) atomically; returns the path."""
    out = check_figure_path(out)
    suffix = out.suffix.lower()
    tmp = out.with_name(f".{out.stem}.part{out.suffix}")
    try:
        fig.savefig(tmp, dpi=dpi, format=suffix[1:])
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out


def plot_session(data: dict, out: str | os.PathLike, *, dpi: int = 100, **kw) -> Path:
    """`session_figure(data, **kw)` written to `out`."""
    return save_figure(session_figure(data, **kw), out, dpi=dpi)


# ---------------------------------------------------------------------------
# a store's summary


def _groups(manifest) -> list[tuple[str, Any]]:
    """(label, rows) of each split / test group with rows, in GROUPS order."""
    import polars as pl

    out = []
    for split, gen, label in GROUPS:
        expr = pl.col("split") == split
        if gen is not None:
            expr &= pl.col("generalization") == gen
        rows = manifest.filter(expr)
        if rows.height:
            out.append((label, rows))
    rest = manifest.filter(~pl.col("split").is_in(["train", "val", "test"]) | pl.col("split").is_null())
    if rest.height:
        out.append(("other", rest))
    return out


def _strip(ax, groups: list[tuple[str, np.ndarray]], *, colour: str, offset: float = 0.0, marker: str = "o", hollow: bool = False, label: str | None = None, box: bool = True) -> None:
    rng = np.random.default_rng(0)
    for i, (_, v) in enumerate(groups):
        v = v[np.isfinite(v)]
        if not len(v):
            continue
        x = i + offset + rng.uniform(-0.12, 0.12, len(v))
        kw = {"facecolors": "none", "edgecolors": colour} if hollow else {"color": colour}
        ax.scatter(x, v, s=14 if len(v) < 200 else 5, alpha=0.75 if len(v) < 200 else 0.35, marker=marker, lw=0.9, zorder=3, label=label if i == 0 else None, rasterized=len(v) > 500, **kw)
        if box and len(v) >= 3:
            ax.boxplot([v], positions=[i + offset], widths=0.35, showfliers=False, zorder=2, medianprops={"color": colour, "lw": 1.6}, boxprops={"color": "0.45"}, whiskerprops={"color": "0.45"}, capprops={"color": "0.45"})


def _fmt_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "n/a"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def summary_figure(manifest, *, title: str | None = None, width_in: float = 14.0):
    """Fidelity distributions across the converted (``ok``) sessions of a manifest
    (Polars DataFrame, as `Store.manifest`): by split / test group, and per joint."""
    import polars as pl

    Figure = _figure_class()
    ok = manifest.filter(pl.col("status") == "ok") if "status" in manifest.columns else manifest
    if ok.height == 0:
        raise PlotError(title or "store", "no converted sessions to summarise")
    groups = _groups(ok)
    labels = [f"{label}\n(n={rows.height})" for label, rows in groups]

    def col(name: str) -> list[tuple[str, np.ndarray]]:
        return [(label, rows[name].cast(pl.Float64).fill_null(np.nan).to_numpy() if name in rows.columns else np.full(rows.height, np.nan)) for label, rows in groups]

    fig = Figure(figsize=(width_in, width_in * 1.0), dpi=100, layout="constrained")
    gs = fig.add_gridspec(3, 2, width_ratios=[1, 1.25])
    hours = float(np.nansum(ok["duration_s"].cast(pl.Float64).fill_null(0).to_numpy())) / 3600 if "duration_s" in ok.columns else float("nan")
    failed = manifest.filter(pl.col("status") != "ok").height if "status" in manifest.columns else 0
    fsolves = int(ok["failed_solves"].fill_null(0).sum()) if "failed_solves" in ok.columns else 0
    solves = int(ok["solves"].fill_null(0).sum()) if "solves" in ok.columns else 0
    head = f"{title}\n" if title else ""
    fig.suptitle(f"{head}{ok.height} converted sessions ({_fmt_duration(hours * 3600)} of recording), {failed} not converted \u00b7 failed QP solves {fsolves} of {solves:,}", fontsize=11, linespacing=1.5)

    def deg_axis(ax, values):
        v = np.concatenate([x for _, x in values]) if values else np.zeros(0)
        v = v[np.isfinite(v) & (v > 0)]
        if len(v) and v.max() / max(v.min(), 1e-12) > 30:
            ax.set_yscale("log")
        ax.set_ylabel("degrees", fontsize=8)
        ax.grid(axis="y", color="0.9", lw=0.6)
        ax.tick_params(labelsize=7.5)

    ax = fig.add_subplot(gs[0, 0])
    med = col("rms_deg_median")
    _strip(ax, med, colour="#1f77b4")
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_xlim(-0.6, len(labels) - 0.4)
    ax.set_title("median over joints of the per-joint RMS error, per session", fontsize=9, loc="left")
    deg_axis(ax, med)

    def paired(ax, first, second, title):
        """Two strips per group (filled circles left, hollow diamonds right), in degrees."""
        (a, a_label, a_colour), (b, b_label, b_colour) = first, second
        _strip(ax, a, colour=a_colour, offset=-0.18, label=a_label)
        _strip(ax, b, colour=b_colour, offset=0.18, marker="D", hollow=True, label=b_label)
        ax.set_xticks(range(len(labels)), labels, fontsize=8)
        ax.set_xlim(-0.6, len(labels) - 0.4)
        ax.set_title(title, fontsize=9, loc="left")
        ax.legend(fontsize=7.5, loc="upper right")
        deg_axis(ax, a + b)

    paired(fig.add_subplot(gs[1, 0]), (col("rms_deg_max"), "worst joint", "#d62728"), (col("thumb_rms_deg_max"), "worst thumb joint", "#9467bd"), "worst joint RMS error per session")

    ax = fig.add_subplot(gs[0, 1])
    per_joint = []
    for j in JOINT_NAMES:
        c = f"rms_deg_{j}"
        per_joint.append(ok[c].cast(pl.Float64).fill_null(np.nan).to_numpy() if c in ok.columns else np.full(ok.height, np.nan))
    colours = {"THUMB": "#9467bd", "INDEX": "#1f77b4", "MIDDLE": "#2ca02c", "RING": "#ff7f0e", "PINKY": "#8c564b"}
    rng = np.random.default_rng(1)
    for i, (j, v) in enumerate(zip(JOINT_NAMES, per_joint)):
        v = v[np.isfinite(v)]
        colour = colours[j.split("_")[0]]
        if len(v) >= 3:
            ax.boxplot([v], positions=[i], widths=0.6, showfliers=False, medianprops={"color": colour, "lw": 1.6}, boxprops={"color": "0.45"}, whiskerprops={"color": "0.45"}, capprops={"color": "0.45"})
        if len(v):
            ax.scatter(i + rng.uniform(-0.15, 0.15, len(v)), v, s=8 if len(v) < 200 else 3, color=colour, alpha=0.7 if len(v) < 200 else 0.3, zorder=3, rasterized=len(v) > 500)
    ax.set_xticks(range(len(JOINT_NAMES)), JOINT_NAMES, rotation=60, ha="right", fontsize=7)
    ax.set_xlim(-0.7, len(JOINT_NAMES) - 0.3)
    ax.set_title("per-joint RMS error across sessions", fontsize=9, loc="left")
    deg_axis(ax, [("", v) for v in per_joint])

    ax = fig.add_subplot(gs[1, 1])
    clipped, valid = col("clipped_fraction"), col("valid_fraction")
    _strip(ax, [(n, 100 * v) for n, v in valid], colour="#2ca02c", offset=-0.18, label="simulated (valid) frames")
    _strip(ax, [(n, 100 * v) for n, v in clipped], colour="#ff7f0e", offset=0.18, marker="s", label="frames with a clipped reference")
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_xlim(-0.6, len(labels) - 0.4)
    ax.set_ylim(-3, 103)
    ax.set_ylabel("% of frames", fontsize=8)
    ax.set_title("valid and clipped frames per session", fontsize=9, loc="left")
    ax.grid(axis="y", color="0.9", lw=0.6)
    ax.tick_params(labelsize=7.5)
    ax.legend(fontsize=7.5, loc="center right")

    # the measured input, readable without ground truth (docs/tendon.md)
    paired(
        fig.add_subplot(gs[2, 0]), (col("noise_deg_median"), "reference noise (median joint)", "#17becf"),
        (col("tracking_error_deg_p99"), "worst-joint departure, p99 of frames", "#e377c2"),
        "the measured input: estimated noise, and how far the achieved pose departs",
    )  # fmt: skip

    ax = fig.add_subplot(gs[2, 1])
    share = []
    for j in JOINT_NAMES:
        c = f"out_of_range_{j}"
        v = ok[c].cast(pl.Float64).fill_null(np.nan).to_numpy() if c in ok.columns else np.full(ok.height, np.nan)
        share.append(100 * float(np.nanmean(v)) if np.isfinite(v).any() else 0.0)
    ax.bar(range(len(JOINT_NAMES)), share, color=[colours[j.split("_")[0]] for j in JOINT_NAMES], width=0.7)
    ax.set_xticks(range(len(JOINT_NAMES)), JOINT_NAMES, rotation=60, ha="right", fontsize=7)
    ax.set_xlim(-0.7, len(JOINT_NAMES) - 0.3)
    ax.set_ylim(0, max(1.0, 1.15 * max(share)))
    ax.set_ylabel("% of valid frames", fontsize=8)
    ax.set_title("references outside MyoHand's range, per joint (mean over sessions)", fontsize=9, loc="left")
    ax.grid(axis="y", color="0.9", lw=0.6)
    ax.tick_params(labelsize=7.5)
    return fig


def plot_summary(manifest, out: str | os.PathLike, *, dpi: int = 100, **kw) -> Path:
    """`summary_figure(manifest, **kw)` written to `out`."""
    return save_figure(summary_figure(manifest, **kw), out, dpi=dpi)


# ---------------------------------------------------------------------------
# stores


def plot_stored_session(store, name: str, out: str | os.PathLike, *, start: float = 0.0, seconds: float | None = 10.0, dpi: int = 100, **kw) -> Path:
    """The figure of a stored session's window [start, start + seconds) written to `out`.
    `store`: an `e2t.store.Store` or its URL."""
    from e2t.store import open_store

    check_figure_path(out)  # before the reading and drawing
    if isinstance(store, (str, os.PathLike)):
        store = open_store(store)
    name = resolve_session(store, name)
    s = store.session(name)
    start, end = check_window(s, start, seconds, PlotError)
    data = s.read(start, end)
    muscles = s.tendon.muscle_names or None
    return plot_session(data, out, dpi=dpi, report=s.report, info=s.row, channel_names=s.channel_names, muscle_names=muscles, **kw)


def plot_store_summary(store, out: str | os.PathLike, *, dpi: int = 100) -> Path:
    """The summary figure of a store (an `e2t.store.Store` or its URL) written to `out`."""
    from e2t.store import open_store

    check_figure_path(out)
    if isinstance(store, (str, os.PathLike)):
        store = open_store(store)
    try:
        fig = summary_figure(store.manifest, title=str(store.url))
    except PlotError as e:
        raise PlotError(store.url, e.problem) from None
    return save_figure(fig, out, dpi=dpi)


def stream_log_figure(log):
    """A figure of a stream log (`e2t stream --log`, a Polars frame or CSV path): the
    decoder's compute time per chunk and the age of the newest output at publication,
    over the stream's time."""
    from e2t.stream.log import read_log

    df = read_log(log) if isinstance(log, (str, os.PathLike)) else log
    if df.height == 0:
        raise PlotError(str(log), "the stream log has no chunks")
    t = df["received"].to_numpy() - float(df["received"][0])
    fig = _figure_class()(figsize=(10, 4.5), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    c = df["compute_ms"].to_numpy()
    ax1.plot(t, c, lw=0.6, color="tab:blue")
    ax1.set_ylabel("compute per chunk (ms)", fontsize=8)
    ax1.set_title(f"stream log: {df.height} chunks; compute median {np.median(c):.3f} ms, p99 {np.percentile(c, 99):.3f} ms", fontsize=9)
    a = df["age_ms"].to_numpy()
    ok = np.isfinite(a)
    ax2.plot(t[ok], a[ok], lw=0.6, color="tab:red")
    ax2.set_ylabel("output age at publication (ms)", fontsize=8)
    ax2.set_xlabel("stream time (s)", fontsize=8)
    for ax in (ax1, ax2):
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    return fig


# ---------------------------------------------------------------------------
# the command line


def png_size(path: Path) -> str:
    try:
        from PIL import Image

        with Image.open(path) as im:
            return f"{im.width}x{im.height}"
    except Exception:
        return "?"
