"""The emg2pose reader: layout, values, partial reads, and every bad case."""

from __future__ import annotations

import h5py
import numpy as np
import polars as pl
import pytest
from conftest import STEM, write_h5

import e2t
from e2t.errors import SourceError


def test_reads_layout_dtypes_and_metadata(tmp_path):
    p = write_h5(tmp_path / f"{STEM}.hdf5", n=1000)
    s = e2t.read_session(p)
    assert s.time.dtype == np.float64 and s.time.shape == (1000,)
    assert s.emg.dtype == np.float32 and s.emg.shape == (1000, 16)
    assert s.joint_angles.dtype == np.float32 and s.joint_angles.shape == (1000, 20)
    assert s.ik_valid.dtype == bool and s.ik_valid.all()
    m = s.meta
    assert (m.filename, m.side, m.user, m.stage, m.sample_rate) == (STEM, "left", "abc123", "FingerTaps", 2000.0)
    assert m.session == STEM.split("-recording-")[0]
    assert m.num_samples == 1000 and m.warnings == ()
    with h5py.File(p) as f:
        raw = f["emg2pose/timeseries"][:]
    np.testing.assert_array_equal(s.emg, raw["emg"])
    np.testing.assert_array_equal(s.time, raw["time"])


@pytest.mark.parametrize("angle_dtype,emg_dtype,time_dtype", [("<f8", "<f4", "<f8"), ("<f2", "<f8", "<f8"), (">f4", ">f4", ">f8")])
def test_accepts_any_float_width(tmp_path, angle_dtype, emg_dtype, time_dtype):
    p = write_h5(tmp_path / f"{STEM}.hdf5", angle_dtype=angle_dtype, emg_dtype=emg_dtype, time_dtype=time_dtype)
    s = e2t.read_session(p)
    with h5py.File(p) as f:
        raw = f["emg2pose/timeseries"][:]
    assert s.joint_angles.dtype == np.float32 and s.emg.dtype == np.float32
    np.testing.assert_allclose(s.joint_angles, raw["joint_angles"].astype(np.float32))
    np.testing.assert_array_equal(s.time, raw["time"].astype(np.float64))


def test_ik_failure_is_all_zero_frames(tmp_path):
    def mutate(rec):
        rec["joint_angles"][100:150] = 0.0
        rec["joint_angles"][200, :19] = 0.0  # one angle non-zero: valid

    s = e2t.read_session(write_h5(tmp_path / f"{STEM}.hdf5", mutate=mutate))
    expect = np.ones(400, bool)
    expect[100:150] = False
    np.testing.assert_array_equal(s.ik_valid, expect)


def test_partial_read_returns_the_range_and_reads_only_it(tmp_path):
    p = write_h5(tmp_path / f"{STEM}.hdf5", n=20000)
    full = e2t.read_session(p)
    part = e2t.read_session(p, start=1.0, end=2.5)
    assert part.offset == 2000 and len(part) == 3000
    np.testing.assert_array_equal(part.emg, full.emg[2000:5000])
    np.testing.assert_array_equal(part.time, full.time[2000:5000])

    # samples outside the range are poisoned: a reader that loads them would fail
    def poison(rec):
        rec["emg"][:1000] = np.nan
        rec["emg"][10000:] = np.nan

    q = write_h5(tmp_path / f"{STEM[:-5]}_right.hdf5", n=20000, mutate=poison)
    with pytest.raises(SourceError):
        e2t.read_session(q)
    assert len(e2t.read_session(q, start=1.0, end=4.0)) == 6000


def _err(path, **kw) -> str:
    with pytest.raises(SourceError) as ei:
        e2t.read_session(path, **kw)
    assert str(path) in str(ei.value)  # every error names the file
    return ei.value.problem


def test_not_hdf5_and_truncated(tmp_path):
    txt = tmp_path / f"{STEM}.hdf5"
    txt.write_text("hello, not HDF5\n")
    assert "not a readable HDF5" in _err(txt)
    good = write_h5(tmp_path / f"{STEM[:-5]}_right.hdf5", n=5000)
    data = good.read_bytes()
    cut = tmp_path / "cut" / good.name
    cut.parent.mkdir()
    cut.write_bytes(data[: len(data) // 2])
    msg = _err(cut)
    assert "truncated" in msg
    assert "no such file" in _err(tmp_path / "missing_right.hdf5")


def test_missing_group_dataset_field(tmp_path):
    p = tmp_path / f"{STEM}.hdf5"
    with h5py.File(p, "w") as f:
        f.create_group("other")
    assert "missing group '/emg2pose'" in _err(p)
    with h5py.File(p, "w") as f:
        f.create_group("emg2pose")
    assert "missing dataset '/emg2pose/timeseries'" in _err(p)
    with h5py.File(p, "w") as f:
        f.create_group("emg2pose").create_dataset("timeseries", data=np.zeros(10))
    assert "not a compound dataset" in _err(p)
    write_h5(p, fields=("time", "emg"))
    assert "missing field 'joint_angles'" in _err(p)


def test_wrong_field_shape_and_dtype(tmp_path):
    p = write_h5(tmp_path / f"{STEM}.hdf5", emg_shape=(8,))
    assert "field 'emg' has shape (8,), expected (16,)" in _err(p)
    p = write_h5(tmp_path / f"{STEM}.hdf5", angle_shape=(21,))
    assert "field 'joint_angles' has shape (21,)" in _err(p)
    p = write_h5(tmp_path / f"{STEM}.hdf5", emg_dtype="<i4")
    assert "expected a float" in _err(p)


def test_time_problems(tmp_path):
    t = 1e9 + np.arange(400) / 2000.0
    # what real recordings do is read, reported and flagged, never an error
    t_back = t.copy()
    t_back[200] = t_back[150]
    s = e2t.read_session(write_h5(tmp_path / f"{STEM}.hdf5", time=t_back))
    assert any("non-monotonic time at sample 200" in w for w in s.meta.warnings)
    assert s.time_report["backwards"] == 1 and s.time_report["breaks"] == 2  # back, then a long step forward
    t_dup = t.copy()
    t_dup[300] = t_dup[299]
    s = e2t.read_session(write_h5(tmp_path / f"{STEM}.hdf5", time=t_dup))
    assert any("duplicate time at sample 300" in w for w in s.meta.warnings)
    assert s.time_report["repeated"] == 1
    t_hole = np.concatenate([t[:100], t[140:]])  # 40 samples (20 ms) dropped
    s = e2t.read_session(write_h5(tmp_path / f"{STEM}.hdf5", n=len(t_hole), time=t_hole))
    rep = s.time_report
    assert rep["holes"] == 1 and rep["missing_samples"] == 40 and abs(rep["longest_hole_s"] - 0.020) < 1e-6
    assert any("1 hole(s) in time (40 samples missing, the longest 20.0 ms" in w for w in s.meta.warnings)
    np.testing.assert_array_equal(e2t.source.emg2pose.time_breaks(s.time), [99])
    # clock jitter well inside a sample period is not a break
    rng = np.random.default_rng(0)
    s = e2t.read_session(write_h5(tmp_path / f"{STEM}.hdf5", time=t + 5e-5 * rng.standard_normal(len(t))))
    assert s.time_report["breaks"] == 0 and s.meta.warnings == ()
    assert 3e-5 < s.time_report["jitter_s"] < 1e-4  # steps' std is sqrt(2) x 50 us
    assert "0.5 ms" in _err(write_h5(tmp_path / f"{STEM}.hdf5", time=1e9 + np.arange(400) / 1000.0))
    t_nan = t.copy()
    t_nan[10] = np.nan
    assert "time is not finite at sample 10" in _err(write_h5(tmp_path / f"{STEM}.hdf5", time=t_nan))


def test_non_finite_values(tmp_path):
    def nan_emg(rec):
        rec["emg"][123, 4] = np.nan

    def inf_angles(rec):
        rec["joint_angles"][7, 0] = np.inf

    msg = _err(write_h5(tmp_path / f"{STEM}.hdf5", mutate=nan_emg))
    assert "emg has NaN or inf" in msg and "sample 123" in msg
    msg = _err(write_h5(tmp_path / f"{STEM}.hdf5", mutate=inf_angles))
    assert "joint_angles has NaN or inf" in msg and "sample 7" in msg


def test_sample_rate_side_and_channels(tmp_path):
    assert "sample_rate is 1000" in _err(write_h5(tmp_path / f"{STEM}.hdf5", attrs={"sample_rate": 1000.0}))
    assert "missing attribute 'sample_rate'" in _err(write_h5(tmp_path / f"{STEM}.hdf5", attrs={"sample_rate": None}))
    assert "num_channels is 8" in _err(write_h5(tmp_path / f"{STEM}.hdf5", attrs={"num_channels": 8}))
    odd = tmp_path / "session-x.hdf5"  # no side in the name: the attribute decides
    assert "side must be 'left' or 'right', got 'both'" in _err(write_h5(odd, attrs={"side": "both"}))
    assert e2t.read_session(write_h5(odd, attrs={"side": "right"})).meta.side == "right"


def test_attribute_quirks_are_read_leniently(tmp_path):
    p = write_h5(
        tmp_path / f"{STEM}.hdf5",
        attrs={"user": np.bytes_(b"abc123"), "stage": np.array(["FingerTaps"], dtype=h5py.string_dtype()),
               "sample_rate": np.float32(2000.0), "num_channels": np.int32(16)},
    )
    m = e2t.read_session(p).meta
    assert (m.user, m.stage, m.sample_rate) == ("abc123", "FingerTaps", 2000.0)


def test_disagreements_name_the_winner(tmp_path):
    # the public fixture's side attribute contradicts its file name: the file name wins
    p = write_h5(tmp_path / f"{STEM}.hdf5", attrs={"side": "right", "filename": "something-else"})
    m = e2t.read_session(p).meta
    assert m.side == "left" and m.filename == STEM
    assert any("side='right'" in w and "file name wins" in w for w in m.warnings)
    assert any("filename=" in w and "file name wins" in w for w in m.warnings)
    # a metadata row wins over attributes
    m = e2t.read_session(p, row={"user": "row-user", "stage": "FingerTaps", "side": "left"}).meta
    assert m.user == "row-user"
    assert any("user='abc123'" in w and "metadata wins" in w for w in m.warnings)


def test_open_source_reconciles_files_and_rows(dataset):
    src = e2t.open_source(dataset)
    n = len(src)
    assert n == 5 and src.problems == []
    files = sorted(dataset.glob("*.hdf5"))
    # a macOS resource fork and a stray file are skipped silently
    (dataset / f"._{files[0].name}").write_bytes(b"\x00\x05\x16\x07junk")
    (dataset / "README.txt").write_text("stray")
    # a file without a row, and a row without a file
    (dataset / "sub").mkdir()
    extra = write_h5(dataset / "sub" / "2023-01-01-1672531200-aaaaa-cv-emg-pose-train@2-recording-0_right.hdf5")
    files[1].unlink()
    src = e2t.open_source(dataset)
    assert len(src) == n - 1
    msgs = {str(p) for p in src.problems}
    assert any(str(extra) in m and "no row" in m for m in msgs)
    assert any(files[1].name in m and "no file" in m for m in msgs)
    assert not any("._" in m or "README" in m for m in msgs)
    assert len(src.problems) == 2


def test_splits_and_generalization(synth_dir):
    src = e2t.open_source(synth_dir)
    md = src.metadata
    assert md["held_out_user"].dtype == pl.Boolean
    test = src.select("test")
    assert set(test["generalization"].to_list()) == {"user", "stage", "user_stage"}
    for g in ("user", "stage", "user_stage"):
        rows = src.select("test", g)
        assert rows.height >= 1
        hu, hs = g in ("user", "user_stage"), g in ("stage", "user_stage")
        assert rows["held_out_user"].to_list() == [hu] * rows.height
        assert rows["held_out_stage"].to_list() == [hs] * rows.height
    assert src.select("train").height + src.select("val").height + test.height == len(src)
    assert md.filter(e2t.split_filter("train"))["held_out_user"].sum() == 0
    with pytest.raises(ValueError, match="split must be one of"):
        e2t.split_filter("dev")


def test_metadata_alternative_name_and_bad_rows(dataset):
    (dataset / "metadata.csv").rename(dataset / "emg2pose_metadata.csv")
    assert len(e2t.open_source(dataset)) == 5
    p = dataset / "emg2pose_metadata.csv"
    lines = p.read_text().splitlines()
    lines[1] = lines[1].replace(",test,", ",holdout,")
    p.write_text("\n".join(lines) + "\n")
    src = e2t.open_source(dataset)
    assert len(src) == 4
    assert any("split 'holdout'" in str(x) for x in src.problems)
    p.write_text("filename,user\nx,y\n")
    with pytest.raises(SourceError, match="missing column"):
        e2t.open_source(dataset)
    p.unlink()
    with pytest.raises(SourceError, match="no metadata file"):
        e2t.open_source(dataset)


def test_source_read_uses_metadata_row(synth_dir):
    src = e2t.open_source(synth_dir)
    name = src.metadata["filename"][0]
    s = src.read(name, start=0.5, end=1.0)
    assert len(s) == 1000 and s.meta.user == src.row(name)["user"]
    with pytest.raises(KeyError):
        src.row("nope")
