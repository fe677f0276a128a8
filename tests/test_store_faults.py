"""The store under faults and hostile input, each injected the way a user meets it:
a concurrent ``--overwrite``, a dangling symbolic link or a FIFO in the dataset, a
session named like a temporary file, HDF5 external links and external storage, a
session with no simulated frame, a reconvert under an open reader, a manifest or a
zarr.json that lies. Small files (400-2,000 samples) keep each conversion short."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import signal
from pathlib import Path

import h5py
import numpy as np
import polars as pl
import pytest
import zarr

from conftest import write_h5
from e2t import store as st
from e2t.convert.driver import convert, info, validate
from e2t.errors import ConvertError, SourceError

BASE = "2023-02-01-1675209600-fault-cv-emg-pose-train@2"
HEADER = ["session", "user", "stage", "start", "end", "side", "filename", "moving_hand", "held_out_user", "held_out_stage", "split", "generalization"]


def stem(k: int, side: str = "left") -> str:
    return f"{BASE}-recording-{k}_{side}"


def make_dataset(root: Path, stems: list[str], n: int = 800, mutate=None) -> Path:
    """A dataset folder: one small session file per stem, and its metadata.csv."""
    root.mkdir(parents=True, exist_ok=True)
    with (root / "metadata.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for s in stems:
            side = s.rsplit("_", 1)[1] if s.rsplit("_", 1)[1] in ("left", "right") else "left"
            w.writerow([BASE, "fault1", "FingerTaps", "", "", side, s, side, "False", "False", "train", ""])
    for s in stems:
        write_h5(root / f"{s}.hdf5", n=n, mutate=mutate, attrs={"side": "left", "session": BASE, "filename": s})
    return root


def marker(dst: Path, name: str) -> dict:
    return json.loads((dst / "sessions" / name / "zarr.json").read_text())["attributes"]["e2t"]


def row(dst: Path, name: str) -> dict:
    return st.read_manifest(st.Location(str(dst))).filter(pl.col("filename") == name).row(0, named=True)


@pytest.fixture
def one(tmp_path) -> tuple[Path, Path, str]:
    """A one-session dataset converted once: (source folder, store, session name)."""
    src = make_dataset(tmp_path / "src", [stem(0)])
    dst = tmp_path / "s.zarr"
    rep = convert(src, dst, workers=0, progress=False)
    assert rep.converted == 1 and rep.exit_code == 0, rep.table()
    return src, dst, stem(0)


# ---------------------------------------------------------------------------
# Deliver 1: convert never destroys good data


def failing_compute(session, preset="track", **params):
    """compute_tendons, except that it raises, or kills its worker process when
    E2T_TEST_KILL is set (a worker that dies: out of memory, a segfault)."""
    if os.environ.get("E2T_TEST_KILL") == "1":
        os.kill(os.getpid(), signal.SIGKILL)
    raise RuntimeError("the new parameters do not converge")


def _group_bytes(dst: Path, name: str) -> dict:
    g = dst / "sessions" / name
    return {str(p.relative_to(g)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(g.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("how", ["raises", "worker killed"])
def test_a_rerun_that_fails_keeps_the_converted_version(one, monkeypatch, how):
    """New parameters force a reconversion; the computation fails (an exception in
    process, or the worker process SIGKILLed): the converted version, byte for byte,
    and its manifest row stay, the failure is reported and in `rerun_error`."""
    src, dst, name = one
    before, row0 = _group_bytes(dst, name), row(dst, name)
    if how == "worker killed":
        monkeypatch.setenv("E2T_TEST_KILL", "1")
    rep = convert(src, dst, workers=1 if how == "worker killed" else 0, keep_bits=12, progress=False, compute="test_store_faults:failing_compute")
    assert rep.exit_code == 1 and [n for n, _ in rep.kept_failed] == [name], rep.table()
    assert ("worker process died" if how == "worker killed" else "do not converge") in dict(rep.failures)[name]
    assert _group_bytes(dst, name) == before
    r = row(dst, name)
    assert r["status"] == "ok" and r["write_id"] == row0["write_id"] and r["params_hash"] == row0["params_hash"]
    assert r["rerun_error"] and "kept" in rep.table()
    assert st.open_store(dst).session(name).samples == row0["samples"]
    assert validate(dst).ok
    assert "failed to convert again" in info(dst)
    # a later run with the parameters that work converts it again and clears the note
    monkeypatch.delenv("E2T_TEST_KILL", raising=False)
    rep = convert(src, dst, workers=0, keep_bits=12, progress=False)
    assert rep.converted == 1 and rep.exit_code == 0 and row(dst, name)["rerun_error"] is None


def test_overwrite_while_another_convert_holds_the_lock_deletes_nothing(one):
    src, dst, name = one
    before = sorted(p.relative_to(dst) for p in dst.rglob("*") if p.name != st.LOCK)
    with st.store_lock(st.Location(str(dst))):  # another run holds the store
        with pytest.raises(ConvertError, match="another e2t convert"):
            convert(src, dst, workers=0, progress=False, overwrite=True)
        assert sorted(p.relative_to(dst) for p in dst.rglob("*") if p.name != st.LOCK) == before
    assert validate(dst).ok


def test_dangling_symlink_on_a_rerun_keeps_the_converted_version(one):
    src, dst, name = one
    m0, r0 = marker(dst, name), row(dst, name)
    f = src / f"{name}.hdf5"
    f.unlink()
    f.symlink_to(src / "gone" / "disk" / f"{name}.hdf5")  # an unmounted disk looks the same
    rep = convert(src, dst, workers=0, progress=False)
    assert [n for n, _ in rep.kept] == [name] and "symbolic link to a missing file" in rep.kept[0][1]
    assert "kept" in rep.table() and rep.failed == 0
    assert marker(dst, name) == m0  # the group untouched
    r1 = row(dst, name)
    assert r1["status"] == "ok" and "symbolic link" in r1["source_problem"]
    assert {k: v for k, v in r1.items() if k != "source_problem"} == {k: v for k, v in r0.items() if k != "source_problem"}
    assert validate(dst).ok
    s = st.open_store(dst).session(name)
    assert s.samples == 800
    out = info(dst)
    assert "the converted version kept (1)" in out and "symbolic link to a missing file" in out


def test_fifo_is_refused_by_its_type_without_blocking(tmp_path):
    src = make_dataset(tmp_path / "src", [stem(0), stem(1)])
    fifo = src / f"{stem(1)}.hdf5"
    fifo.unlink()
    os.mkfifo(fifo)
    signal.alarm(60)  # a FIFO opened for reading would block forever
    try:
        rep = convert(src, tmp_path / "s.zarr", workers=0, progress=False)
        with pytest.raises(SourceError, match="FIFO"):
            from e2t.source.emg2pose import read_session

            read_session(fifo)
    finally:
        signal.alarm(0)
    assert rep.converted == 1 and rep.failed == 1
    assert "FIFO" in dict(rep.failures)[stem(1)]


def test_a_session_named_like_a_temporary_file_survives_reruns(tmp_path):
    name = f"{BASE}-recording-0_left.tmp-0123456789ab"
    src = make_dataset(tmp_path / "src", [name])
    dst = tmp_path / "s.zarr"
    assert convert(src, dst, workers=0, progress=False).converted == 1
    m0 = marker(dst, name)
    rep = convert(src, dst, workers=0, progress=False)  # the rerun removes temporary files
    assert rep.up_to_date == 1 and marker(dst, name) == m0
    assert validate(dst).ok
    # what the store's own temporary names look like is refused as a session name
    for bad in (".e2t-new-abc", "zarr.json", "zarr." + "0" * 32 + ".partial", "../../x", "a/b", ""):
        with pytest.raises(st.StoreError):
            st.check_name(bad)


def test_a_failed_rewrite_leaves_the_old_version(one, monkeypatch):
    import errno

    import e2t.store.write as w

    src, dst, name = one
    m0 = marker(dst, name)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(w, "write_arrays", full)
    rep = convert(src, dst, workers=0, progress=False, keep_bits=12)  # new parameters: a rewrite
    assert rep.stopped and "is full" in rep.stopped
    assert marker(dst, name) == m0
    assert not [p for p in (dst / "sessions").iterdir() if p.name.startswith(".e2t-")]


def test_stranded_old_version_is_put_back(one):
    src, dst, name = one
    g = dst / "sessions" / name
    old = dst / "sessions" / ".e2t-old-0123"
    g.rename(old)  # a kill between the two renames of a non-atomic swap
    (dst / "sessions" / ".e2t-new-4567").mkdir()
    st.remove_temp_files(st.Location(str(dst)))
    assert g.is_dir() and not old.exists() and not (dst / "sessions" / ".e2t-new-4567").exists()
    assert validate(dst).ok


def _external_link_file(path: Path, target: Path) -> None:
    with h5py.File(path, "w") as f:
        f["emg2pose"] = h5py.ExternalLink(str(target), "/emg2pose")


def test_hdf5_external_link_is_refused_unless_allowed_and_then_checksummed(tmp_path):
    name = stem(0)
    src = make_dataset(tmp_path / "src", [name])
    data = tmp_path / "src" / "outside"
    data.mkdir()
    real = src / f"{name}.hdf5"
    real.rename(data / "real.h5")
    _external_link_file(real, Path("outside/real.h5"))
    dst = tmp_path / "s.zarr"
    rep = convert(src, dst, workers=0, progress=False)
    assert rep.failed == 1 and "external link" in dict(rep.failures)[name] and "--allow-external" in dict(rep.failures)[name]
    rep = convert(src, dst, workers=0, progress=False, allow_external=True)
    assert rep.converted == 1, rep.table()
    h = hashlib.sha256(real.read_bytes() + (data / "real.h5").read_bytes()).hexdigest()
    assert row(dst, name)["source_sha256"] == h == marker(dst, name)["source"]["sha256"]
    # the outside bytes change, the stub does not: a rerun sees it and converts again
    with h5py.File(data / "real.h5", "r+") as f:
        ts = f["emg2pose/timeseries"]
        rec = ts[...]
        rec["emg"][10, 0] += 1.0
        ts[...] = rec
    rep = convert(src, dst, workers=0, progress=False, allow_external=True)
    assert rep.converted == 1 and rep.up_to_date == 0
    assert st.open_store(dst).session(name).emg[10, 0] == np.float32(rec["emg"][10, 0])
    assert validate(dst, source=src).ok


def test_external_raw_storage_is_refused(tmp_path):
    name = stem(0)
    src = make_dataset(tmp_path / "src", [name])
    f = src / f"{name}.hdf5"
    with h5py.File(f, "r") as h:
        rec = h["emg2pose/timeseries"][...]
        attrs = dict(h["emg2pose"].attrs)
    raw = src / "raw.bin"
    raw.write_bytes(rec.tobytes())
    f.unlink()
    with h5py.File(f, "w") as h:
        g = h.create_group("emg2pose")
        g.create_dataset("timeseries", shape=rec.shape, dtype=rec.dtype, external=[(str(raw), 0, raw.stat().st_size)])
        g.attrs.update(attrs)
    from e2t.source.emg2pose import read_session

    with pytest.raises(SourceError, match="keeps its bytes in the external file .*raw.bin"):
        read_session(f)
    s = read_session(f, allow_external=True)
    assert np.array_equal(s.emg, rec["emg"])


# ---------------------------------------------------------------------------
# every chunk written, each with its CRC32C; a session without simulated frames


def test_all_ik_failure_session_validates_and_every_chunk_is_written(tmp_path):
    def zero(rec):
        rec["joint_angles"][:] = 0.0

    name = stem(0)
    src = make_dataset(tmp_path / "src", [name], n=2000, mutate=zero)
    dst = tmp_path / "s.zarr"
    rep = convert(src, dst, workers=0, progress=False)
    assert rep.converted == 1, rep.table()
    r = validate(dst)
    assert r.ok, r.text()
    g = dst / "sessions" / name
    for arr in ("tendon/ctrl", "tendon/act", "tendon/valid", "emg"):
        meta = json.loads((g / arr / "zarr.json").read_text())
        sh = meta["codecs"][0]["configuration"]
        assert [c["name"] for c in sh["codecs"]][-1] == "crc32c"
        assert [c["name"] for c in sh["index_codecs"]] == ["bytes", "crc32c"]
        n = -(-meta["chunk_grid"]["configuration"]["chunk_shape"][0] // sh["chunk_shape"][0])
        shard = next(p for p in (g / arr / "c").rglob("*") if p.is_file()).read_bytes()
        index = np.frombuffer(shard[-(16 * n + 4) : -4], dtype="<u8").reshape(n, 2)
        assert not np.any(index == np.iinfo(np.uint64).max), arr  # no chunk left to the fill value
    ctrl = zarr.open_array(str(g / "tendon/ctrl"), mode="r")[...]
    assert np.isnan(ctrl).all()


def test_zarr_python_verifies_the_chunk_crc32c(one):
    src, dst, name = one
    shard = next(p for p in (dst / "sessions" / name / "emg" / "c").rglob("*") if p.is_file())
    b = bytearray(shard.read_bytes())
    b[40] ^= 0x01  # one bit inside the first chunk's compressed bytes
    shard.write_bytes(bytes(b))
    with pytest.raises(Exception, match="(?i)checksum|crc"):
        zarr.open_array(str(dst / "sessions" / name / "emg"), mode="r")[...]


# ---------------------------------------------------------------------------
# Deliver 5: the version a reader opened


def test_reconvert_under_an_open_store_is_refused_by_write_id(one):
    src, dst, name = one
    assert marker(dst, name)["write_id"] == row(dst, name)["write_id"] and len(row(dst, name)["write_id"]) == 32
    early = st.open_store(dst)
    rep = convert(src, dst, workers=0, progress=False, keep_bits=12)  # rewrites the session
    assert rep.converted == 1
    with pytest.raises(st.StoreError, match="the store changed since it was opened"):
        early.session(name)
    assert st.open_store(dst).session(name).samples == 800  # opened again: the new version


def test_a_session_opened_before_a_reconvert_never_reads_the_new_version(one):
    """A StoredSession opened, then its session converted again: its next read is a
    StoreError "the store changed", never the new version's values under the old row."""
    src, dst, name = one
    s = st.open_store(dst).session(name)
    old = np.asarray(s.tendon.ctrl[:])
    assert np.array_equal(np.asarray(s.emg[:100]), s.read(0.0, 0.05)["emg"])
    rep = convert(src, dst, workers=0, progress=False, keep_bits=12)
    assert rep.converted == 1
    for read in (lambda: s.tendon.ctrl[:], lambda: s.emg[:100], lambda: s.read()):
        with pytest.raises(st.StoreError, match="the store changed since it was opened"):
            read()
    new = np.asarray(st.open_store(dst).session(name).tendon.ctrl[:])
    assert not np.array_equal(np.nan_to_num(new), np.nan_to_num(old))  # 12 kept bits: another version


@pytest.mark.parametrize("fault", ["deleted", "emptied"])
def test_a_missing_or_empty_shard_is_an_error_in_store_session_reads(one, fault):
    """zarr-python reads a missing or empty shard as the fill value; the store's
    session arrays refuse it, naming session, array and shard."""
    src, dst, name = one
    s = st.open_store(dst).session(name)
    shard = next(p for p in (dst / "sessions" / name / "tendon" / "ctrl" / "c").rglob("*") if p.is_file())
    if fault == "deleted":
        shard.unlink()
    else:
        shard.write_bytes(b"")
    with pytest.raises(st.StoreError, match=rf"array 'tendon/ctrl', shard 0: {'missing' if fault == 'deleted' else 'empty'}"):
        s.tendon.ctrl[:10]
    with pytest.raises(st.StoreError, match="tendon/ctrl"):
        s.read()
    with pytest.raises(st.StoreError, match="tendon/ctrl"):
        np.asarray(s.tendon.ctrl)
    assert np.asarray(s.emg[:10]).shape == (10, 16)  # the other arrays still read


# ---------------------------------------------------------------------------
# Deliver 4: the manifest and zarr.json checked before use


def _rewrite_manifest(dst: Path, **cols) -> None:
    loc = st.Location(str(dst))
    st.write_manifest(loc, st.read_manifest(loc).with_columns(**{k: pl.lit(v) for k, v in cols.items()}))


def test_manifest_samples_longer_than_the_arrays_is_refused(one):
    src, dst, name = one
    _rewrite_manifest(dst, samples=2**40)
    with pytest.raises(st.StoreError, match=r"the manifest says 1099511627776 samples, the session.s marker 800: the manifest does not describe this group"):
        st.open_store(dst).session(name)


def test_incomplete_sessions_are_left_out_with_a_warning(one):
    src, dst, name = one
    doc = json.loads((dst / "sessions" / name / "zarr.json").read_text())
    doc["attributes"]["e2t"]["complete"] = False
    (dst / "sessions" / name / "zarr.json").write_text(json.dumps(doc))
    s = st.open_store(dst)
    with pytest.warns(UserWarning, match="left out.*missing or incomplete"):
        assert s.complete() == []
    with pytest.raises(st.StoreError, match="incomplete"):
        s.session(name)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda m: m.update(data_type="complex256"), "unknown data type 'complex256'"),
        (lambda m: m["codecs"][0]["configuration"]["codecs"].append({"name": "lzma9"}), "unknown codec 'lzma9'"),
        (lambda m: m["codecs"][0]["configuration"].update(chunk_shape=[800 * 1024, 16]), "does not divide|bytes decoded"),
        (lambda m: m["chunk_grid"]["configuration"].update(chunk_shape=[2**40, 16]), "shard of|bytes decoded|does not divide"),
        (None, "not valid JSON"),
    ],
)
def test_bad_zarr_json_is_an_error_naming_the_array(one, change, message):
    src, dst, name = one
    p = dst / "sessions" / name / "emg" / "zarr.json"
    if change is None:
        p.write_text(p.read_text()[:-20])
    else:
        m = json.loads(p.read_text())
        change(m)
        p.write_text(json.dumps(m))
    with pytest.raises(st.StoreError, match=message) as e:
        st.open_store(dst).session(name)
    assert f"sessions/{name}/emg" in str(e.value)
    r = validate(dst, quick=True)
    assert not r.ok and any(f"sessions/{name}/emg" in p for p in r.problems)


def test_check_array_meta_bounds_before_allocation():
    ok = {"zarr_format": 3, "node_type": "array", "shape": [40000, 16], "data_type": "float32", "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [49152, 16]}}, "codecs": [{"name": "sharding_indexed", "configuration": {"chunk_shape": [16384, 16], "codecs": [{"name": "bytes"}, {"name": "crc32c"}]}}], "fill_value": 0.0}
    m = st.check_array_meta(json.dumps(ok), "x/emg", shape=(40000, 16), dtype="float32")
    assert m["chunk"] == (16384, 16) and m["codecs"] == ["bytes", "crc32c"] and m["index_codecs"] == ["bytes", "crc32c"]
    huge = json.loads(json.dumps(ok))
    huge["codecs"][0]["configuration"]["chunk_shape"] = [49152 * 32, 16]  # 100 MB decoded for a 40,000-sample array
    huge["chunk_grid"]["configuration"]["chunk_shape"] = [49152 * 32, 16]
    with pytest.raises(st.StoreError, match="x/emg.*bytes decoded"):
        st.check_array_meta(huge, "x/emg")
    with pytest.raises(st.StoreError, match="more than"):
        st.check_array_meta({**ok, "shape": [2**40, 16]}, "x/emg")
    with pytest.raises(st.StoreError, match=r"shape \[40000, 16\] in zarr.json"):
        st.check_array_meta(ok, "x/emg", shape=(40001, 16))
    with pytest.raises(st.StoreError, match="missing"):
        st.check_array_meta(None, "x/emg")


# ---------------------------------------------------------------------------
# Deliver 6: inspect on a file that declares more than it holds


def test_inspect_a_file_declaring_1e10_rows_is_a_clear_error(tmp_path, capsys):
    from e2t.cli import main

    rec = np.zeros(1, dtype=[("time", "<f8"), ("joint_angles", "<f4", (20,)), ("emg", "<f4", (16,))])
    p = tmp_path / f"{stem(0)}.hdf5"
    q = tmp_path / f"{stem(1)}.hdf5"
    for path, rows in ((p, 10**10), (q, 10**6)):
        with h5py.File(path, "w") as f:
            g = f.create_group("emg2pose")
            g.create_dataset("timeseries", shape=(rows,), maxshape=(None,), chunks=(1000,), dtype=rec.dtype)
            g.attrs.update({"sample_rate": 2000.0, "side": "left", "user": "u", "stage": "s", "session": BASE})
    assert main(["inspect", str(p)]) == 2  # the command line's exit status for an e2t error
    err = capsys.readouterr().err
    assert "declares 10,000,000,000 samples" in err and "Traceback" not in err and "MemoryError" not in err
    from e2t.source.emg2pose import read_session

    with pytest.raises(SourceError, match="declares 10,000,000,000 samples"):
        read_session(p)
    with pytest.raises(SourceError, match="chunks of 1000 samples are not stored"):  # never written: fill values
        read_session(q)


def test_virtual_dataset_is_refused_unless_allowed(tmp_path):
    from e2t.source.emg2pose import read_session
    from e2t.source.files import source_checksum

    name = stem(0)
    src = make_dataset(tmp_path / "src", [name])
    f = src / f"{name}.hdf5"
    real = tmp_path / "real.h5"
    f.rename(real)
    with h5py.File(real, "r") as h:
        ds = h["emg2pose/timeseries"]
        layout = h5py.VirtualLayout(shape=ds.shape, dtype=ds.dtype)
        layout[:] = h5py.VirtualSource(ds)
        attrs = dict(h["emg2pose"].attrs)
        rec = ds[...]
    with h5py.File(f, "w") as h:
        g = h.create_group("emg2pose")
        g.create_virtual_dataset("timeseries", layout)
        g.attrs.update(attrs)
    with pytest.raises(SourceError, match="virtual dataset reading .*real.h5"):
        read_session(f)
    assert np.array_equal(read_session(f, allow_external=True).emg, rec["emg"])
    sha, ext = source_checksum(f, allow_external=True)
    assert ext == [str(real)] and sha == hashlib.sha256(f.read_bytes() + real.read_bytes()).hexdigest()


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root reads files whatever their permissions")
def test_unreadable_permissions_on_a_rerun_keep_the_converted_version(one):
    src, dst, name = one
    m0 = marker(dst, name)
    f = src / f"{name}.hdf5"
    os.utime(f, ns=(1, 1))  # the stat differs: the file must be read again
    f.chmod(0)
    try:
        rep = convert(src, dst, workers=0, progress=False)
    finally:
        f.chmod(0o644)
    assert [n for n, _ in rep.kept] == [name] and "cannot open" in rep.kept[0][1]
    assert marker(dst, name) == m0
