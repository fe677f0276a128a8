"""The e2t store format: layout, bit-exactness, codecs, the marker, the manifest, the API."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import polars as pl
import pytest
import zarr

import e2t
from e2t import store as st
from e2t.convert.driver import convert, validate
from e2t.hand.myohand import JOINT_NAMES
from e2t.tendon.params import QP_STATUS
from e2t.tendon.loop import compute_tendons


@pytest.fixture(scope="module")
def converted(synth_dir, tmp_path_factory) -> Path:
    """The synthetic dataset (5 sessions of 3 s) converted once, with the real tendon loop."""
    dst = tmp_path_factory.mktemp("store") / "store.zarr"
    rep = convert(synth_dir, dst, workers=0, progress=False)
    assert rep.exit_code == 0, rep.table()
    assert rep.converted == 5
    return dst


def h5_fields(path):
    with h5py.File(path, "r") as f:
        rec = f["emg2pose/timeseries"][...]
    return rec


# ---------------------------------------------------------------------------
# pure functions


def test_round_mantissa_bounds_and_specials():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(0, 1, 10000), rng.uniform(-3, 3, 10000), [0.0, 1.0, -0.0, np.nan, np.inf, -np.inf]])
    for keep in (8, 12, 16, 20):
        y = st.round_mantissa(x, keep)
        assert y.dtype == np.float32
        f = np.isfinite(x)
        x32 = x.astype(np.float32)
        rel = np.abs(y[f].astype(np.float64) - x32[f]) / np.maximum(np.abs(x32[f]), 1e-30)
        assert rel.max() <= 2.0 ** -(keep + 1) * (1 + 1e-6)
        # the dropped mantissa bits are zero
        drop = 23 - keep
        assert np.all((y[f].view(np.uint32) & np.uint32((1 << drop) - 1)) == 0)
        assert np.isnan(y[-3]) and y[-2] == np.inf and y[-1] == -np.inf
        # values in [0, 1] stay in [0, 1]
        u = y[:10000]
        assert u.min() >= 0 and u.max() <= 1
    assert np.array_equal(st.round_mantissa(x, 23).view(np.uint32), x.astype(np.float32).view(np.uint32))
    with pytest.raises(ValueError):
        st.round_mantissa(x, 0)


def test_round_mantissa_ties_to_even():
    # 1 + 2^-17 is exactly halfway between two 16-bit-mantissa values: goes to the even one (1.0)
    one = np.float32(1.0)
    half_ulp = np.float32(2.0**-17)
    assert st.round_mantissa(np.array([one + half_ulp]), 16)[0] == one
    three_halves = np.float32(1.0 + 2.0**-16 + 2.0**-17)  # halfway above an odd one: rounds up
    assert st.round_mantissa(np.array([three_halves]), 16)[0] == np.float32(1.0 + 2.0**-15)


def test_time_layout_regular_is_bit_exact_else_array():
    t = 1670313600.0 + 36000 + np.arange(5000) / 2000.0
    lay = st.time_layout(t)
    assert lay["storage"] == "regular"
    assert np.array_equal(st.regular_time(lay, 0, 5000), t)
    assert np.array_equal(st.regular_time(lay, 100, 200), t[100:200])
    jitter = t.copy()
    jitter[1234] += 1e-6  # a few ulps at 1.7e9 s
    assert st.time_layout(jitter)["storage"] == "array"
    t2 = t[0] + np.arange(5000) * 0.0005  # the same grid, computed otherwise: not bit-equal, so kept exactly
    if not np.array_equal(t2, t):
        assert st.time_layout(t2)["storage"] == "array"


def test_params_hash_is_stable_and_sensitive():
    a = {"preset": "track", "effort": 1e-6, "keep_bits": 16}
    assert st.params_hash(a) == st.params_hash(dict(reversed(list(a.items()))))
    assert st.params_hash(a) != st.params_hash({**a, "effort": 2e-6})
    assert st.params_hash(a) != st.params_hash({**a, "keep_bits": 23})


# ---------------------------------------------------------------------------
# a converted store


def test_layout_and_bit_exact_sources(converted, synth_dir):
    s = e2t.open_store(converted)  # the package-level export
    assert s.manifest.height == 5
    assert set(s.manifest["status"]) == {"ok"}
    for name in s.sessions():
        ss = s.session(name)
        path = Path(ss.row["source_path"])
        assert path.parent == Path(synth_dir)
        rec = h5_fields(path)
        emg, ja = ss.emg[...], ss.joint_angles[...]
        assert emg.dtype == np.float32 and emg.shape == (len(rec), 16)
        assert ja.dtype == np.float32 and ja.shape == (len(rec), 20)
        # bit for bit, against the HDF5 fields read with h5py only
        assert np.array_equal(emg.view(np.uint32), np.ascontiguousarray(rec["emg"]).view(np.uint32))
        assert np.array_equal(ja.view(np.uint32), np.ascontiguousarray(rec["joint_angles"]).view(np.uint32))
        assert np.array_equal(ss.time(), rec["time"])
        assert ss.attrs["time"]["storage"] == "regular"  # e2t synth writes start + k/2000 exactly
        with pytest.raises(KeyError):  # so no time array
            ss.array("time")
        iv = ss.ik_valid[...]
        assert iv.dtype == bool and np.array_equal(iv, np.any(np.abs(rec["joint_angles"]) > 1e-6, axis=1))
        # tendon outputs at 500 Hz
        n = -(-len(rec) // 4)
        for k, w in (("ctrl", 39), ("act", 39), ("joint_angles", 20)):
            a = getattr(ss.tendon, k)
            assert a.shape == (n, w) and a.dtype == np.float32
        assert ss.tendon.status.dtype == np.uint8 and ss.tendon.valid.dtype == bool
        assert np.array_equal(ss.tendon.time(), rec["time"][::4])
        # names as attributes
        assert tuple(ss.emg.attrs["channels"]) == st.EMG_NAMES
        assert tuple(ss.joint_angles.attrs["joints"]) == JOINT_NAMES
        assert len(ss.tendon.ctrl.attrs["muscles"]) == 39
        assert list(ss.tendon.status.attrs["codes"]) == list(QP_STATUS)
        assert ss.emg.metadata.dimension_names == ("time", "channel")


def test_tendon_outputs_match_compute_tendons(converted):
    s = st.open_store(converted)
    name = s.sessions()[0]
    ss = s.session(name)
    keep = ss.attrs["keep_bits"]
    r = compute_tendons(e2t.read_session(ss.row["source_path"]), ctrl_bits=keep)  # convert applies the stored precision
    valid = ss.tendon.valid[...]
    assert np.array_equal(valid, r.valid)
    assert np.array_equal(ss.tendon.status[...], r.status)
    assert np.array_equal(ss.tendon.ctrl[...][valid], r.ctrl[valid])  # the stored controls are the applied ones
    for k in ("ctrl", "act", "joint_angles"):
        got = ss.tendon.__dict__[k][...]
        want = getattr(r, k)
        assert np.all(np.isnan(got[~valid]))
        assert np.all(np.isfinite(got[valid]))
        err = np.abs(got[valid].astype(np.float64) - want[valid])
        assert np.all(err <= np.abs(want[valid]) * 2.0 ** -(keep + 1) * 1.01 + 1e-30), k
    assert ss.report["rms_deg_max"] == pytest.approx(r.report["rms_deg_max"])
    assert ss.params["preset"] == "track" and ss.params["keep_bits"] == keep
    assert len(ss.runs) == len(r.runs) and ss.runs[0]["first_frame"] == r.runs[0]["first_frame"]


def test_manifest_columns(converted, synth_dir):
    m = st.open_store(converted).manifest
    meta = pl.read_csv(Path(synth_dir) / "metadata.csv")
    assert m["filename"].is_unique().all()
    assert sorted(m["filename"]) == sorted(meta["filename"])
    want = {
        "user": pl.String, "session": pl.String, "stage": pl.String, "side": pl.String, "split": pl.String,
        "generalization": pl.String, "held_out_user": pl.Boolean, "held_out_stage": pl.Boolean,
        "samples": pl.Int64, "duration_s": pl.Float64, "valid_fraction": pl.Float64, "status": pl.String,
        "error": pl.String, "rms_deg_median": pl.Float64, "rms_deg_max": pl.Float64, "thumb_rms_deg_max": pl.Float64,
        "clipped_fraction": pl.Float64, "failed_solves": pl.Int64, "source_size": pl.Int64, "source_sha256": pl.String,
        "e2t_version": pl.String, "params_hash": pl.String, "param_preset": pl.String, "param_keep_bits": pl.Int64,
        "param_effort": pl.Float64, "param_tausmooth": pl.Float64, "frames": pl.Int64,
        "ik_runs_start": pl.List(pl.Int64), "tendon_runs_len": pl.List(pl.Int64),
    }
    for c, t in want.items():
        assert c in m.columns, c
        assert m.schema[c] == t, (c, m.schema[c])
    for r in m.iter_rows(named=True):
        p = Path(r["source_path"])
        assert r["source_sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
        assert r["source_size"] == p.stat().st_size
        assert r["samples"] == 6000 and r["duration_s"] == pytest.approx(3.0)
        assert 0 < r["valid_fraction"] <= 1
        arrays = json.loads(r["arrays"])
        assert arrays["emg"]["shape"] == [6000, 16] and arrays["emg"]["dtype"] == "float32"
        assert arrays["tendon/ctrl"]["shape"] == [1500, 39]
        # valid runs for loaders (2 kHz samples): what the arrays say
        ss = st.open_store(converted).session(r["filename"])
        iv, tv = ss.ik_valid[...], ss.tendon.valid[...]
        assert [r["ik_runs_start"], r["ik_runs_len"]] == list(st.runs_of(iv))
        assert sum(r["ik_runs_len"]) == int(iv.sum())
        assert sum(r["tendon_runs_len"]) == int(np.repeat(tv, 4)[:6000].sum())
        mrow = meta.filter(pl.col("filename") == r["filename"]).row(0, named=True)
        assert (r["split"], r["user"], r["stage"]) == (mrow["split"], mrow["user"], mrow["stage"])
        assert r["held_out_user"] == mrow["held_out_user"]


def test_sessions_by_split_and_generalization(converted):
    s = st.open_store(converted)
    m = s.manifest
    for split in ("train", "val", "test"):
        assert s.sessions(split=split) == m.filter(pl.col("split") == split)["filename"].to_list()
    for g in ("user", "stage", "user_stage"):
        names = s.sessions(split="test", generalization=g)
        assert len(names) >= 1
        assert names == m.filter(pl.col("generalization") == g)["filename"].to_list()
    assert sorted(s.sessions()) == sorted(m["filename"])
    with pytest.raises(ValueError):
        s.sessions(split="nope")
    with pytest.raises(st.StoreError, match="no session"):
        s.session("nope")


class CountingStore(zarr.storage.WrapperStore):
    """Counts the bytes that reads fetch."""

    fetched = 0

    async def get(self, key, prototype, byte_range=None):
        buf = await super().get(key, prototype, byte_range)
        if buf is not None and not key.endswith("zarr.json"):
            CountingStore.fetched += len(buf)
        return buf


def test_time_range_reads_only_its_chunks(synth_dir, tmp_path, monkeypatch):
    monkeypatch.setattr(st.layout, "CHUNK_SAMPLES", 1024)  # a 3 s session becomes 6 chunks
    monkeypatch.setattr(st.layout, "CHUNK_FRAMES", 256)
    monkeypatch.setattr(st.layout, "LONG", 1)  # joint angles and tendon arrays in chunks of those lengths too
    dst = tmp_path / "s.zarr"
    assert convert(synth_dir, dst, workers=0, progress=False, limit=1).exit_code == 0
    s = st.open_store(dst)
    s.loc.zstore = CountingStore(s.loc.zstore)
    ss = s.session(s.sessions()[0])
    assert ss.emg.chunks == (1024, 16)
    assert ss.emg.shards == (6144, 16)
    CountingStore.fetched = 0
    w = ss.read(1.0, 1.2)  # samples 2000..2400: one EMG chunk, one joint-angle chunk, ...
    part = CountingStore.fetched
    CountingStore.fetched = 0
    full = ss.read()
    whole = CountingStore.fetched
    assert part < whole / 3, (part, whole)
    assert np.array_equal(w["emg"], full["emg"][2000:2400])
    assert np.array_equal(w["joint_angles"], full["joint_angles"][2000:2400])
    assert np.array_equal(w["time"], full["time"][2000:2400])
    assert np.array_equal(w["tendon_ctrl"], full["tendon_ctrl"][500:600], equal_nan=True)
    assert np.array_equal(w["tendon_time"], full["time"][2000:2400:4])
    assert int(w["offset"]) == 2000 and int(w["tendon_offset"]) == 500


def test_plain_zarr_reads_every_array_without_e2t(converted):
    code = r"""
import json, sys, numpy as np, zarr, warnings
warnings.simplefilter("ignore")
root = zarr.open_group(sys.argv[1], mode="r")
assert root.attrs["e2t"]["format"] == "e2t-store/1"
n = 0
for name, g in root["sessions"].groups():
    e = g.attrs["e2t"]
    assert e["complete"] is True
    for path, spec in e["arrays"].items():
        a = g[path]
        x = a[...]
        assert list(x.shape) == spec["shape"] and str(x.dtype) == spec["dtype"], path
        n += 1
    t = e["time"]
    t0 = t["start"] + np.arange(g["emg"].shape[0]) / t["rate_hz"]
assert "e2t" not in sys.modules
print(n)
"""
    out = subprocess.run([sys.executable, "-c", code, str(converted)], capture_output=True, text=True, check=True)
    assert int(out.stdout.strip()) == 5 * 13  # 9 arrays (tracking_error among them) and 4 of start states (e2t.tendon.simulate) per session


def test_store_is_smaller_than_the_sources(converted, synth_dir):
    src = sum(p.stat().st_size for p in Path(synth_dir).glob("*.hdf5"))
    size = st.Location(str(converted)).size_bytes()
    # tiny 3 s files carry fixed metadata costs; docs/store.md has the figure for longer sessions (0.75x)
    assert size < 0.9 * src, size / src


# ---------------------------------------------------------------------------
# completeness marker


def test_incomplete_group_is_not_trusted_and_is_redone(converted, tmp_path):
    dst = tmp_path / "c.zarr"
    shutil.copytree(converted, dst)
    s = st.open_store(dst)
    victim = s.sessions()[1]
    zj = dst / "sessions" / victim / "zarr.json"
    doc = json.loads(zj.read_text())
    doc["attributes"]["e2t"]["complete"] = False  # as a killed writer leaves it
    zj.write_text(json.dumps(doc))
    with pytest.raises(st.StoreError, match="incomplete"):
        st.open_store(dst).session(victim)
    rep = validate(dst)
    assert not rep.ok and any(victim in p and "incomplete" in p for p in rep.problems)
    before = {n: (dst / "sessions" / n / "zarr.json").stat().st_mtime_ns for n in s.sessions() if n != victim}
    rep = convert(Path(s.manifest["source_path"][0]).parent, dst, workers=0, progress=False)
    assert rep.exit_code == 0 and rep.converted == 1 and rep.up_to_date == 4
    after = {n: (dst / "sessions" / n / "zarr.json").stat().st_mtime_ns for n in before}
    assert before == after  # the others untouched
    assert validate(dst).ok
    assert st.open_store(dst).session(victim).emg.shape == (6000, 16)


def test_truncated_marker_is_incomplete(converted, tmp_path):
    dst = tmp_path / "t.zarr"
    shutil.copytree(converted, dst)
    name = st.open_store(dst).sessions()[0]
    zj = dst / "sessions" / name / "zarr.json"
    zj.write_bytes(zj.read_bytes()[:200])
    assert st.read_markers(st.Location(str(dst)), [name])[name] is None
    with pytest.raises(st.StoreError):
        st.open_store(dst).session(name)


def test_invalidate_removes_the_marker_first(converted, tmp_path, monkeypatch):
    dst = tmp_path / "i.zarr"
    shutil.copytree(converted, dst)
    loc = st.Location(str(dst))
    name = st.open_store(dst).sessions()[0]
    calls = []
    real = loc.delete
    monkeypatch.setattr(loc, "delete", lambda key: (calls.append(key), real(key)))
    st.invalidate_session(loc, name)
    assert calls[0] == f"sessions/{name}/zarr.json"
    assert not (dst / "sessions" / name).exists()


# ---------------------------------------------------------------------------
# manifest and opening


def test_manifest_write_is_atomic_and_leaves_no_temp(tmp_path):
    loc = st.Location(str(tmp_path / "m.zarr"))
    st.create_root(loc)
    rows = [st.manifest_row({"filename": f"f{i}", "split": "train"}, status="skipped", error="x") for i in range(3)]
    st.write_manifest(loc, st.manifest_frame(rows))
    assert [p.name for p in (tmp_path / "m.zarr").iterdir() if "tmp" in p.name] == []
    m = st.read_manifest(loc)
    assert m["filename"].to_list() == ["f0", "f1", "f2"] and set(m["status"]) == {"skipped"}
    merged = st.merge_manifest(m, [st.manifest_row({"filename": "f1", "split": "val"}, status="pending")])
    assert merged.height == 3 and merged.filter(pl.col("filename") == "f1")["status"][0] == "pending"


def test_open_store_errors(tmp_path):
    with pytest.raises(st.StoreError, match="no such store"):
        st.open_store(tmp_path / "nothing")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "x.txt").write_text("hi")
    with pytest.raises(st.StoreError, match="not an e2t store"):
        st.open_store(tmp_path / "plain")
    z = zarr.open_group(str(tmp_path / "z.zarr"), mode="w")
    z.attrs["x"] = 1
    with pytest.raises(st.StoreError, match="not an e2t store"):
        st.open_store(tmp_path / "z.zarr")


def test_open_store_reads_only_root_and_manifest(converted, monkeypatch):
    seen = []
    real = st.Location.read_bytes

    def spy(self, key):
        seen.append(key)
        return real(self, key)

    monkeypatch.setattr(st.Location, "read_bytes", spy)
    s = st.open_store(converted)
    _ = s.manifest, s.sessions(split="test")
    assert seen == ["zarr.json", st.MANIFEST]


def test_file_url_store(converted, tmp_path):
    s = st.open_store("file://" + str(converted))
    assert s.manifest.height == 5
    ss = s.session(s.sessions()[0])
    assert ss.emg[:10].shape == (10, 16)


def test_rows_of_failures_are_typed_like_ok_rows():
    ok = st.manifest_row({"filename": "a", "split": "train", "held_out_user": False}, status="failed", error="boom", params={"preset": "track", "effort": 1e-6, "keep_bits": 16}, phash="h")
    df = st.manifest_frame([ok])
    assert df.schema["held_out_user"] == pl.Boolean and df.schema["param_effort"] == pl.Float64
    assert df["error"][0] == "boom"


def test_no_stray_env(converted):
    # the store written by tests holds no absolute temp paths inside array metadata
    for p in Path(converted, "sessions").rglob("zarr.json"):
        doc = json.loads(p.read_text())
        if doc.get("node_type") == "array":
            assert str(converted) not in json.dumps(doc)
    assert os.path.exists(Path(converted) / st.MANIFEST)


def test_tracking_error_is_stored_and_masks_training_frames(converted):
    """The per-frame worst-joint departure is in the store, the manifest summarises the
    measured input, and WindowDataset can drop frames whose controls miss the pose."""
    from e2t.convert.driver import info
    from e2t.loader import WindowDataset

    store = e2t.open_store(converted)
    m = store.manifest
    name = m["filename"][0]
    s = store.session(name)
    te = s.tendon.tracking_error[...]
    valid = s.tendon.valid[...]
    assert te.shape == valid.shape and np.all(np.isnan(te[~valid])) and np.all(te[valid] >= 0)
    rep = s.report
    assert abs(float(np.median(te[valid])) - rep["tracking_error_deg"]["median"]) < 1e-3
    for col in ("noise_deg_median", "out_of_range_fraction", "tracking_error_deg_p99", "time_breaks"):
        assert m[col].null_count() == 0, col
    assert "the measured input (no ground truth needed):" in info(converted)
    full = WindowDataset(converted, fields=("tendon_valid",), window=1000, skip_invalid=False)
    thr = float(np.nanmedian(te))
    masked = WindowDataset(converted, fields=("tendon_valid",), window=1000, skip_invalid=False, max_tracking_error_deg=thr)
    loose = WindowDataset(converted, fields=("tendon_valid",), window=1000, skip_invalid=False, max_tracking_error_deg=1e9)
    idx = [i for i in range(len(full)) if full.index_session[i] == full.sessions.index(name)]
    a, b, c = (d.read_batch(idx)["tendon_valid"] for d in (full, masked, loose))
    np.testing.assert_array_equal(a, c)
    assert b.sum() < a.sum() and not np.any(b & ~a)
    # frame by frame: a 2 kHz sample is kept when its model frame's error is within the threshold
    for w, i0 in zip(range(len(idx)), masked.read_batch(idx)["window_start"]):
        k = np.arange(i0, i0 + 1000) // 4
        np.testing.assert_array_equal(b[w], a[w] & (te[k] <= thr))
    with pytest.raises(ValueError, match="tendon_valid"):
        WindowDataset(converted, fields=("emg",), max_tracking_error_deg=1.0)
