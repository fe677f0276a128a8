"""`e2t plot`: a session's figure and a store's summary, as PNG files that show something."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402

import e2t  # noqa: E402
from e2t.pictures import plot  # noqa: E402
from e2t.convert.driver import convert  # noqa: E402
from e2t.hand.myohand import JOINT_NAMES  # noqa: E402
from e2t.store import open_store  # noqa: E402


@pytest.fixture(scope="module")
def store_path(synth_dir, tmp_path_factory) -> Path:
    """The synthetic dataset (5 sessions of 3 s, every split and test group) converted."""
    dst = tmp_path_factory.mktemp("plotstore") / "store.zarr"
    rep = convert(synth_dir, dst, workers=0, progress=False)
    assert rep.exit_code == 0, rep.table()
    return dst


@pytest.fixture(scope="module")
def store(store_path):
    return open_store(store_path)


def cli(argv: list[str]) -> int:
    """The e2t command line, as the console script runs it."""
    from e2t.cli import main

    return main(argv)


def pixels(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def region(img: np.ndarray, ax) -> np.ndarray:
    """The pixels inside an axes (matplotlib's display coordinates start bottom left)."""
    b = ax.get_window_extent()
    h = img.shape[0]
    y0, y1 = int(round(h - b.y1)) + 2, int(round(h - b.y0)) - 2
    x0, x1 = int(round(b.x0)) + 2, int(round(b.x1)) - 2
    return img[y0:y1, x0:x1]


def colours(px: np.ndarray) -> int:
    q = px.reshape(-1, 3).astype(np.uint32)
    return len(np.unique(q[:, 0] << 16 | q[:, 1] << 8 | q[:, 2]))


def assert_not_blank(px: np.ndarray, what: str, *, min_std: float = 8.0, min_colours: int = 6) -> None:
    assert px.size, what
    assert px.std() > min_std, f"{what}: pixel std {px.std():.1f} (blank?)"
    assert colours(px) >= min_colours, f"{what}: only {colours(px)} distinct colours"


def test_session_figure_panels_are_drawn(store, tmp_path):
    name = store.sessions()[0]
    s = store.session(name)
    data = s.read()
    fig = plot.session_figure(data, report=s.report, info=s.row, channel_names=s.channel_names, muscle_names=s.tendon.muscle_names)
    out = plot.save_figure(fig, tmp_path / "s.png", dpi=100)
    img = pixels(out)
    assert img.shape == (1425, 1500, 3)  # 15 x 14.25 inches at 100 dpi
    assert_not_blank(img, "whole figure", min_colours=200)
    axes = fig.axes
    # EMG, 5 fingers, heat map, its colour bar, traces
    assert len(axes) == 9
    for ax in axes:
        assert_not_blank(region(img, ax), f"panel {ax.get_title()!r}")
    # the heat map is a heat map: many colours, and the grey of frames not simulated shows
    heat = region(img, axes[6])
    assert colours(heat) > 50
    assert not data["tendon_valid"].all()
    grey = np.all(np.abs(heat.astype(int) - round(0.86 * 255)) <= 2, axis=-1)
    assert 0.02 < grey.mean() < 0.9
    # the fidelity numbers are in the title
    title = fig.get_suptitle()
    assert name in title and f"{s.report['rms_deg_median']:.3g}\u00b0" in title and "failed solves 0" in title
    # every joint's RMS is in its finger's legend
    texts = " ".join(t.get_text() for ax in axes[1:6] for t in ax.get_legend().get_texts())
    for j in JOINT_NAMES:
        short = j.split("_", 1)[1]
        assert f"{short} {s.report['rms_deg'][j]:.3g}\u00b0" in texts


def test_session_figure_of_a_window_has_the_window_axis(store, tmp_path):
    name = store.sessions()[1]
    out = plot.plot_stored_session(store, name, tmp_path / "w.png", start=1.0, seconds=1.5, dpi=50)
    img = pixels(out)
    assert img.shape == (712, 750, 3)
    assert_not_blank(img, "window figure", min_colours=100)
    fig = plot.session_figure(store.session(name).read(1.0, 2.5), info=store.session(name).row)
    lo, hi = fig.axes[0].get_xlim()
    assert abs(lo - 1.0) < 1e-3 and abs(hi - 2.5) < 2e-3
    assert "1.00\u20132.50 s of 3.0 s" in fig.get_suptitle()


def test_figure_from_a_session_and_its_result_without_a_store(synth_dir, store, tmp_path):
    path = sorted(synth_dir.glob("*.hdf5"))[0]
    s = e2t.read_session(path, start=0.5, end=2.5)
    r = e2t.compute_tendons(s)
    data = plot.session_data(s, r)
    stored = store.session(path.stem).read(0.5, 2.5)
    assert set(data) == set(stored)
    for k in data:
        assert np.shape(data[k]) == np.shape(stored[k]), k
    # the same seconds as the store gives for the same window
    t, tt = plot.seconds_axes(data)
    t2, tt2 = plot.seconds_axes(stored)
    np.testing.assert_allclose(t, t2, atol=1e-9)
    assert abs(tt[0] - 0.5) < 1e-9 and abs(tt2[0] - 0.5) < 1e-9
    out = plot.plot_session(data, tmp_path / "direct.png", report=r.report, info=plot.session_info(s, r), dpi=40)
    img = pixels(out)
    assert img.shape == (570, 600, 3)
    assert_not_blank(img, "figure from a Session", min_colours=100)


def test_summary_figure(store, tmp_path):
    out = plot.plot_store_summary(store, tmp_path / "summary.png")
    img = pixels(out)
    assert img.shape == (1400, 1400, 3)
    fig = plot.summary_figure(store.manifest, title=str(store.url))
    fig.savefig(tmp_path / "again.png", dpi=100)
    img = pixels(tmp_path / "again.png")
    assert len(fig.axes) == 6
    for ax in fig.axes[:5]:  # the last (out-of-range shares) may be empty: clean synthetic data stays in range
        px = region(img, ax).astype(int)
        # mostly white with a few markers: count the coloured (marker) pixels
        coloured = (px.max(axis=-1) - px.min(axis=-1)) > 40
        assert coloured.sum() > 40, f"summary panel {ax.get_title()!r}: {coloured.sum()} coloured pixels"
        assert colours(px.astype(np.uint8)) >= 6
    # every split and test group of the synthetic data is on the x axis
    labels = " ".join(t.get_text() for t in fig.axes[0].get_xticklabels())
    for group in ("train", "val", "test: user", "test: stage", "test: user+stage"):
        assert group in labels
    assert "5 converted sessions" in fig.get_suptitle()


def test_envelope_shows_every_sample():
    """The EMG panel's min/max envelope covers every sample: of a 10 s window (20,000
    samples in 3,000 slices) the last second is there, and a spike in the last sample."""
    rng = np.random.default_rng(0)
    t = np.arange(20_000) / 2000.0
    y = rng.standard_normal(20_000)
    y[-1] = 50.0
    tb, lo, hi = plot._envelope(t, y, 3000)
    assert len(tb) == 3000 and hi.max() == 50.0 and lo.min() == y.min()
    assert t[-1] - tb[-1] < 4 / 2000 and tb[0] - t[0] < 4 / 2000  # the slices span the whole window
    starts = np.linspace(0, 20_000, 3001).astype(int)
    for i in rng.integers(0, 3000, 20):  # each slice's extremes, by brute force
        assert hi[i] == y[starts[i] : starts[i + 1]].max() and lo[i] == y[starts[i] : starts[i + 1]].min()
    y2 = rng.standard_normal((7, 3))  # fewer samples than slices, and columns
    tb2, lo2, hi2 = plot._envelope(np.arange(7.0), y2, 10)
    np.testing.assert_array_equal(lo2, y2)
    np.testing.assert_array_equal(hi2, y2)
    np.testing.assert_array_equal(tb2, np.arange(7.0))


def test_invalid_spans():
    t = np.arange(10) / 500.0
    v = np.array([1, 1, 0, 0, 1, 1, 1, 0, 1, 0], dtype=bool)
    spans = plot.invalid_spans(t, v)
    dt = 1 / 500
    assert len(spans) == 3
    np.testing.assert_allclose(spans[0], (2 * dt - dt / 2, 3 * dt + dt / 2))
    np.testing.assert_allclose(spans[2], (9 * dt - dt / 2, 9 * dt + dt / 2))
    assert plot.invalid_spans(t, np.ones(10, bool)) == []


def test_cli_plot_and_summary(store_path, store, tmp_path, capsys):
    name = store.sessions()[2]
    assert cli(["plot", str(store_path), name[-20:], "-o", str(tmp_path / "a.png"), "--seconds", "2", "--dpi", "40"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert pixels(tmp_path / "a.png").shape == (570, 600, 3)
    assert cli(["plot", str(store_path), "--summary", "-o", str(tmp_path / "b.png"), "--dpi", "50"]) == 0
    assert pixels(tmp_path / "b.png").shape == (700, 700, 3)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["plot", "{store}", "no-such-session", "-o", "{tmp}/x.png"], ["no session 'no-such-session'", "{store}"]),
        (["plot", "{store}", "recording", "-o", "{tmp}/x.png"], ["ambiguous", "{store}"]),
        (["plot", "{store}", "{name}", "-o", "{tmp}/x.png", "--start", "99"], ["past its end", "{name}"]),
        (["plot", "{store}", "{name}", "-o", "{tmp}/x.png", "--seconds", "0"], ["--seconds must be > 0", "{name}"]),
        (["plot", "{store}", "{name}", "-o", "{tmp}/x.jpeg"], ["unknown image format '.jpeg'", "x.jpeg", ".png, .pdf, .svg"]),
        (["plot", "{store}", "--summary", "-o", "{tmp}/x.jpgx"], ["unknown image format '.jpgx'", "x.jpgx", ".png, .pdf, .svg"]),
        (["plot", "{store}", "{name}", "-o", "{tmp}/nowhere/x.png"], ["folder does not exist"]),
        (["plot", "{store}", "-o", "{tmp}/x.png"], ["give a SESSION", "{store}"]),
        (["plot", "{store}", "{name}", "--summary", "-o", "{tmp}/x.png"], ["give no SESSION"]),
        (["plot", "{tmp}/not-a-store", "{name}", "-o", "{tmp}/x.png"], ["not-a-store"]),
    ],
)
def test_cli_errors_name_the_store_and_session(store_path, store, tmp_path, capsys, argv, words):
    name = store.sessions()[0]
    fill = {"store": str(store_path), "tmp": str(tmp_path), "name": name}
    rc = cli([a.format(**fill) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("e2t plot: error: ")
    assert "Traceback" not in err
    for w in words:
        assert w.format(**fill) in err
    assert not (tmp_path / "x.png").exists()
