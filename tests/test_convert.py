"""`e2t convert` / `validate` / `info`: selection, failures, resumption, killed runs, URLs."""

from __future__ import annotations

import csv
import errno
import json
import os
import shutil
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import polars as pl
import pytest

from conftest import write_h5
from e2t import store as st
from e2t.cli import main as main_for_tests
from e2t.convert.driver import convert, info, validate
from e2t.errors import ConvertError

BAD_TRUNC = "2023-01-01-1672531200-aaaaa-cv-emg-pose-train@2-recording-0_left"
BAD_GARBAGE = "2023-01-01-1672531200-aaaaa-cv-emg-pose-train@2-recording-1_right"
BAD_NAN = "2023-01-01-1672531200-aaaaa-cv-emg-pose-train@2-recording-2_left"
MISSING = "2023-01-01-1672531200-aaaaa-cv-emg-pose-train@2-recording-3_right"


def add_rows(root: Path, stems: list[str], split: str = "train") -> None:
    meta = root / "metadata.csv"
    with meta.open() as f:
        header = next(csv.reader(f))
    with meta.open("a", newline="") as f:
        w = csv.writer(f)
        for stem in stems:
            row = {
                "session": stem.split("-recording-")[0], "user": "badbad", "stage": "FingerTaps", "start": "1672567200.0",
                "end": "1672567203.0", "side": stem.rsplit("_", 1)[1], "filename": stem, "moving_hand": stem.rsplit("_", 1)[1],
                "held_out_user": "False", "held_out_stage": "False", "split": split, "generalization": "",
            }
            w.writerow([row.get(h, "") for h in header])


@pytest.fixture
def broken(dataset) -> Path:
    """The synthetic dataset plus a truncated file, a non-HDF5 file, a file with NaN EMG
    and a metadata row without a file."""
    good = sorted(dataset.glob("*.hdf5"))[0]
    data = good.read_bytes()
    (dataset / f"{BAD_TRUNC}.hdf5").write_bytes(data[: len(data) // 2])
    (dataset / f"{BAD_GARBAGE}.hdf5").write_bytes(os.urandom(5000))

    def nan(rec):
        rec["emg"][100, 3] = np.nan

    write_h5(dataset / f"{BAD_NAN}.hdf5", n=6000, mutate=nan)
    add_rows(dataset, [BAD_TRUNC, BAD_GARBAGE, BAD_NAN, MISSING])
    return dataset


def marker_mtimes(dst: Path) -> dict[str, int]:
    return {p.parent.name: p.stat().st_mtime_ns for p in (dst / "sessions").glob("*/zarr.json")}


def complete_sessions_are_sound(dst: Path) -> list[str]:
    """Every session with a completeness marker has all its arrays, with the recorded
    shapes and checksums. Returns the complete ones."""
    loc = st.Location(str(dst))
    names = st.list_session_groups(loc)
    markers = st.read_markers(loc, names)
    done = []
    for name, m in markers.items():
        if m is None:
            continue
        g = loc.group(st.session_key(name))
        for path, spec in m["arrays"].items():
            x = g[path][...]
            assert list(x.shape) == spec["shape"], (name, path)
            assert st.array_sha256(x) == spec["sha256"], (name, path)
        done.append(name)
    return done


# ---------------------------------------------------------------------------
# end to end with broken files


def test_broken_files_fail_others_convert(broken, tmp_path):
    dst = tmp_path / "out.zarr"
    rep = convert(broken, dst, workers=2, progress=False)
    assert rep.exit_code == 1
    assert rep.converted == 5 and rep.failed == 3 and rep.skipped == 1
    failures = dict(rep.failures)
    assert set(failures) == {BAD_TRUNC, BAD_GARBAGE, BAD_NAN}
    for name, msg in failures.items():
        assert msg.startswith(str(broken / f"{name}.hdf5")), msg  # names the file first
        assert "Traceback" not in msg and "\n" not in msg
    assert "not a readable HDF5 file" in failures[BAD_GARBAGE]
    assert "truncated" in failures[BAD_TRUNC]
    assert "NaN" in failures[BAD_NAN] and "sample 100" in failures[BAD_NAN]
    text = rep.table()
    assert "failed (3):" in text and BAD_NAN in text and "skipped (1):" in text and MISSING in text
    m = st.open_store(dst).manifest
    assert m.height == 9
    by = dict(zip(m["filename"], m["status"]))
    assert by[BAD_TRUNC] == by[BAD_GARBAGE] == by[BAD_NAN] == "failed" and by[MISSING] == "skipped"
    assert sum(1 for v in by.values() if v == "ok") == 5
    bad = m.filter(pl.col("status") == "failed")
    assert bad["error"].str.contains(".hdf5").all()
    assert bad["source_sha256"].is_not_null().all()  # checksummed even when unreadable as HDF5
    assert not any((dst / "sessions" / n).exists() for n in failures)
    v = validate(dst)
    assert v.ok, v.text()
    out = info(dst)
    assert "3 failed" in out and "1 skipped" in out and BAD_GARBAGE in out and "fidelity over 5 ok sessions" in out

    # again: nothing converted, the failures retried (and failing the same way)
    before = marker_mtimes(dst)
    rep2 = convert(broken, dst, workers=2, progress=False)
    assert rep2.converted == 0 and rep2.up_to_date == 5 and rep2.failed == 3
    assert marker_mtimes(dst) == before
    assert rep2.exit_code == 1

    # fix the broken files: only they are converted
    for name in (BAD_TRUNC, BAD_GARBAGE, BAD_NAN):
        write_h5(broken / f"{name}.hdf5", n=6000)
    rep3 = convert(broken, dst, workers=0, progress=False)
    assert rep3.converted == 3 and rep3.up_to_date == 5 and rep3.failed == 0 and rep3.skipped == 1
    assert rep3.exit_code == 0
    assert marker_mtimes(dst).items() >= before.items()
    assert validate(dst).ok


def test_strict_stops_at_first_failure(broken, tmp_path):
    dst = tmp_path / "strict.zarr"
    rep = convert(broken, dst, workers=0, strict=True, progress=False)
    assert rep.exit_code == 1 and rep.failed == 1 and rep.stopped and "--strict" in rep.stopped
    m = st.open_store(dst).manifest
    assert (m["status"] == "pending").sum() >= 1
    assert "not finished" in rep.table()
    rep2 = convert(broken, dst, workers=0, progress=False)
    assert rep2.pending == 0 and rep2.failed == 3
    assert (st.open_store(dst).manifest["status"] == "pending").sum() == 0


# ---------------------------------------------------------------------------
# resumption and change detection


def test_changed_params_and_sources_are_redone(dataset, tmp_path):
    dst = tmp_path / "c.zarr"
    assert convert(dataset, dst, workers=0, progress=False).converted == 5
    before = marker_mtimes(dst)
    h0 = st.open_store(dst).manifest["params_hash"].unique().to_list()

    # touched but identical: re-hashed, not converted; the next run does not even re-hash
    f = sorted(dataset.glob("*.hdf5"))[0]
    os.utime(f, ns=(time.time_ns(), time.time_ns() + 10**9))
    rep = convert(dataset, dst, workers=0, progress=False)
    assert rep.converted == 0 and rep.unchanged == 1 and rep.up_to_date == 4
    rep = convert(dataset, dst, workers=0, progress=False)
    assert rep.converted == 0 and rep.unchanged == 0 and rep.up_to_date == 5
    assert marker_mtimes(dst) == before

    # content changed: that session is converted again, with its new data
    with h5py.File(f, "r+") as h:
        ds = h["emg2pose/timeseries"]
        rec = ds[10]
        rec["emg"][0] = 123.0
        ds[10] = rec
    rep = convert(dataset, dst, workers=0, progress=False)
    assert rep.converted == 1 and rep.up_to_date == 4
    ss = st.open_store(dst).session(f.stem)
    assert ss.emg[10, 0] == np.float32(123.0)

    # parameters changed: everything selected is converted again, and recorded
    rep = convert(dataset, dst, workers=0, progress=False, params={"effort": 2e-6}, split="test")
    m = st.open_store(dst).manifest
    ntest = (m["split"] == "test").sum()
    assert rep.converted == ntest
    t = m.filter(pl.col("split") == "test")
    assert (t["param_effort"] == 2e-6).all() and t["params_hash"].n_unique() == 1 and t["params_hash"][0] not in h0
    assert (m.filter(pl.col("split") != "test")["param_effort"] == 1e-6).all()  # the others untouched
    assert validate(dst).ok


def test_selection_accumulates(dataset, tmp_path):
    dst = tmp_path / "sel.zarr"
    meta = pl.read_csv(dataset / "metadata.csv")
    rep = convert(dataset, dst, workers=0, progress=False, split="test", generalization="user")
    assert rep.converted == (meta["generalization"] == "user").sum()
    user = meta.filter(pl.col("split") == "train")["user"][0]
    rep = convert(dataset, dst, workers=0, progress=False, users=[user], split="train")
    assert rep.converted == meta.filter((pl.col("user") == user) & (pl.col("split") == "train")).height
    one = meta["filename"][-1]
    rep = convert(dataset, dst, workers=0, progress=False, sessions=[one])
    assert rep.selected == 1
    rep = convert(dataset, dst, workers=0, progress=False, limit=2)
    assert rep.selected == 2
    m = st.open_store(dst).manifest
    assert m.height == len(set(m["filename"])) and (m["status"] == "ok").all()
    with pytest.raises(ConvertError, match="no such session"):
        convert(dataset, dst, workers=0, progress=False, sessions=["nope"])


def test_overwrite_and_foreign_destinations(dataset, tmp_path):
    dst = tmp_path / "o.zarr"
    assert convert(dataset, dst, workers=0, progress=False, limit=1).converted == 1
    rep = convert(dataset, dst, workers=0, progress=False, limit=2, overwrite=True)
    assert rep.converted == 2 and st.open_store(dst).manifest.height == 2
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(ConvertError, match="not an e2t store"):
        convert(dataset, foreign, workers=0, progress=False, overwrite=True)
    assert (foreign / "thesis.tex").read_text() == "keep me"
    with pytest.raises(ConvertError, match="is a file"):
        convert(dataset, foreign / "thesis.tex", workers=0, progress=False)


def test_lock(dataset, tmp_path):
    """The lock is the OS's: held while a convert runs, refused to a second with the
    holder's name, released by the kernel when the holder dies (SIGKILL: no stale lock
    to clear), and never taken over by deleting or rewriting the file."""
    dst = tmp_path / "l.zarr"
    convert(dataset, dst, workers=0, progress=False, limit=1)
    lock = dst / st.LOCK
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; import e2t.store as st; cm = st.store_lock(st.Location(sys.argv[1])); cm.__enter__(); print('held', flush=True); time.sleep(60)", str(dst)],
        stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ConvertError, match=rf"another e2t convert \(pid {holder.pid} on {re.escape(socket.gethostname())}, started \d+, holding it since"):
            convert(dataset, dst, workers=0, progress=False, limit=1)
        lock.write_text("{}")  # what a careless hand does to a lock file: changes nothing
        with pytest.raises(ConvertError, match="another e2t convert"):
            convert(dataset, dst, workers=0, progress=False, limit=1)
    finally:
        holder.kill()
        holder.wait()
    assert convert(dataset, dst, workers=0, progress=False, limit=2).converted == 1  # the dead holder's lock went with it
    assert lock.read_text() == ""  # no holder now


def test_zarr_temp_files_of_a_killed_run(dataset, tmp_path):
    """zarr's LocalStore writes a parent group's ``zarr.json`` through a temporary
    ``zarr.<hex>.partial`` each time a group is created under it; a kill at that moment
    leaves the file (seen in CI). It is not a session: validate passes over it and the
    next convert removes it."""
    dst = tmp_path / "t.zarr"
    convert(dataset, dst, workers=0, progress=False, limit=1)
    left = [dst / "sessions" / "zarr.0123abcd.partial", dst / "zarr.4567ef.partial", dst / f"{st.MANIFEST}.tmp-89ab"]
    for p in left:
        p.write_bytes(b'{"zarr_format": 3, "node_')  # cut short
    v = validate(dst)
    assert v.ok, v.text()
    assert st.open_store(dst).sessions() == st.open_store(dst).manifest.filter(pl.col("status") == "ok")["filename"].to_list()
    assert all(p.exists() for p in left)
    rep = convert(dataset, dst, workers=0, progress=False, limit=1)
    assert rep.up_to_date == 1 and rep.converted == 0
    assert not any(p.exists() for p in left)


# ---------------------------------------------------------------------------
# URLs


def test_memory_url(dataset):
    url = f"memory://e2t-test-{os.getpid()}-{time.time_ns()}/store"
    rep = convert(dataset, url, workers=1, progress=False, limit=3)
    assert rep.exit_code == 0 and rep.converted == 3
    s = st.open_store(url)
    assert s.manifest.height == 3
    ss = s.session(s.sessions()[0])
    rec = h5py.File(ss.row["source_path"])["emg2pose/timeseries"][...]
    assert np.array_equal(ss.emg[...].view(np.uint32), np.ascontiguousarray(rec["emg"]).view(np.uint32))
    assert validate(url).ok
    rep = convert(dataset, url, workers=0, progress=False, limit=3)
    assert rep.converted == 0 and rep.up_to_date == 3


def test_file_url(dataset, tmp_path):
    url = "file://" + str(tmp_path / "f.zarr")
    rep = convert(dataset, url, workers=2, progress=False, limit=3)  # worker processes writing through fsspec
    assert rep.exit_code == 0 and rep.converted == 3
    assert validate(url).ok and validate(tmp_path / "f.zarr").ok
    assert st.open_store(tmp_path / "f.zarr").manifest.height == 3


# ---------------------------------------------------------------------------
# killed runs (real processes, SIGKILL)


def _session_members(sid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            out.append(int(d))
    return out


def _start(src: Path, dst: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "e2t.cli", "convert", str(src), str(dst), "--workers", "2", "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )


def _wait_for(cond, timeout=60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.005)
    return False


@pytest.mark.parametrize("moment", ["first-group", "first-complete", "early"])
def test_killed_run_leaves_nothing_half_done(moment, broken, tmp_path):
    """The synthetic dataset with broken files (and three more good sessions, so the kill
    lands mid-work): converted by a real `e2t convert` process, SIGKILLed, resumed,
    validated."""
    src = broken
    rows = list(csv.DictReader((src / "metadata.csv").open()))
    good = sorted(p for p in src.glob("*.hdf5") if not p.name.startswith("2023-01-01"))
    for i, p in enumerate(good[:3]):
        stem = f"{p.stem.split('-recording-')[0]}-recording-{70 + i}_{p.stem.rsplit('_', 1)[1]}"
        shutil.copy(p, src / f"{stem}.hdf5")
        r = dict(next(r for r in rows if r["filename"] == p.stem))
        r["filename"] = stem
        with (src / "metadata.csv").open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=list(rows[0])).writerow(r)
    n = 8  # convertible sessions; 3 broken files and 1 row without a file besides
    dst = tmp_path / "k.zarr"
    proc = _start(src, dst)
    sessions = dst / "sessions"
    if moment == "first-group":
        cond = lambda: sessions.is_dir() and any(p.is_dir() for p in sessions.iterdir())  # noqa: E731
    elif moment == "first-complete":
        cond = lambda: bool(complete_names(dst))  # noqa: E731
    else:
        cond = lambda: (dst / st.MANIFEST).exists()  # noqa: E731
    assert _wait_for(cond), "the conversion did not get going"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # the workers die with it: nobody goes on writing
    assert _wait_for(lambda: not _session_members(proc.pid), timeout=10), _session_members(proc.pid)

    # nothing looks complete that is not
    done = complete_sessions_are_sound(dst)
    assert len(done) < n
    m = st.read_manifest(st.Location(str(dst)))  # readable: written atomically
    assert set(m["status"]) <= {"pending", "ok", "failed", "skipped"}
    s = st.open_store(dst)
    for name in s.sessions():  # a row says ok only for a complete session
        assert name in done
    v = validate(dst)
    if (m["status"] == "pending").any():  # an unfinished store says so
        assert not v.ok and any("pending" in p for p in v.problems)

    # the next run finishes exactly what is missing
    rep = convert(src, dst, workers=2, progress=False)
    assert rep.converted == n - len(done) and rep.up_to_date == len(done), rep.table()
    assert rep.failed == 3 and rep.skipped == 1 and rep.pending == 0 and rep.exit_code == 1
    assert len(complete_sessions_are_sound(dst)) == n
    v = validate(dst)
    assert v.ok, v.text()
    m = st.open_store(dst).manifest
    assert (m["status"] == "ok").sum() == n and (m["status"] == "failed").sum() == 3


def complete_names(dst: Path) -> list[str]:
    if not (dst / "sessions").is_dir():
        return []
    loc = st.Location(str(dst))
    names = st.list_session_groups(loc)
    return [n for n, m in st.read_markers(loc, names).items() if m is not None]


# ---------------------------------------------------------------------------
# a worker that dies


def crash_compute(session, preset="track", **params):
    """compute_tendons, except that the worker dies on one session."""
    if session.meta.filename.endswith("recording-0_right") and session.meta.user == os.environ.get("E2T_TEST_CRASH_USER"):
        os.kill(os.getpid(), signal.SIGKILL)
    from e2t.tendon.loop import compute_tendons

    return compute_tendons(session, preset, **params)


def test_worker_death_fails_only_its_session(dataset, tmp_path, monkeypatch):
    meta = pl.read_csv(dataset / "metadata.csv")
    victim = meta.filter(pl.col("filename").str.ends_with("recording-0_right")).row(0, named=True)
    monkeypatch.setenv("E2T_TEST_CRASH_USER", victim["user"])
    dst = tmp_path / "w.zarr"
    rep = convert(dataset, dst, workers=2, progress=False, compute="test_convert:crash_compute")
    failures = dict(rep.failures)
    assert victim["filename"] in failures
    assert "worker process died (killed by signal SIGKILL)" in failures[victim["filename"]]
    assert rep.converted == 5 - len(failures) and rep.converted >= 3
    assert rep.exit_code == 1
    assert validate(dst).ok


# ---------------------------------------------------------------------------
# validate finds problems


def test_validate_reports_each_problem(dataset, tmp_path):
    dst = tmp_path / "v.zarr"
    assert convert(dataset, dst, workers=0, progress=False).exit_code == 0
    names = st.open_store(dst).sessions()
    # 1: flip bytes inside a shard (EMG data of one session)
    shard = next(p for p in (dst / "sessions" / names[0] / "emg" / "c").rglob("*") if p.is_file())
    b = bytearray(shard.read_bytes())
    b[len(b) // 3] ^= 0xFF
    shard.write_bytes(bytes(b))
    # 2: remove an array of another
    shutil.rmtree(dst / "sessions" / names[1] / "tendon" / "act")
    # 3: the manifest says another shape for a third
    m = st.read_manifest(st.Location(str(dst)))
    arr = json.loads(m.filter(pl.col("filename") == names[2])["arrays"][0])
    arr["joint_angles"]["shape"] = [5999, 20]
    m = m.with_columns(pl.when(pl.col("filename") == names[2]).then(pl.lit(json.dumps(arr))).otherwise(pl.col("arrays")).alias("arrays"))
    st.write_manifest(st.Location(str(dst)), m)
    # 4: a group nobody knows
    shutil.copytree(dst / "sessions" / names[3], dst / "sessions" / "stray-recording-0_left")
    # 5: NaN where a frame is valid
    loc = st.Location(str(dst))
    g = loc.group(st.session_key(names[4]), mode="r+")
    valid = g["tendon/valid"][...]
    k = int(np.flatnonzero(valid)[5])
    g["tendon/ctrl"][k, 0] = np.nan
    rep = validate(dst)
    assert not rep.ok
    text = "\n".join(rep.problems)
    assert f"sessions/{names[0]}/emg:" in text
    assert f"sessions/{names[1]}/tendon/act: array missing" in text
    assert f"sessions/{names[2]}/joint_angles: shape (6000, 20), the manifest says (5999, 20)" in text
    assert "sessions/stray-recording-0_left: group without a manifest row" in text
    assert f"sessions/{names[4]}/tendon/ctrl: NaN in 1 valid frame(s)" in text
    assert f"sessions/{names[4]}/tendon/ctrl: checksum mismatch" in text
    assert main_for_tests(["validate", str(dst)]) == 1
    q = validate(dst, quick=True)
    assert any("array missing" in p for p in q.problems) and q.bytes_read == 0


def test_validate_checks_sources(dataset, tmp_path):
    dst = tmp_path / "vs.zarr"
    convert(dataset, dst, workers=0, progress=False, limit=2)
    assert validate(dst, source=dataset).ok
    name = st.open_store(dst).sessions()[0]
    with h5py.File(dataset / f"{name}.hdf5", "r+") as h:
        h["emg2pose"].attrs["stage"] = "Changed"
    rep = validate(dst, source=dataset)
    assert any("has changed since conversion" in p for p in rep.problems)


# ---------------------------------------------------------------------------
# the command line


def test_cli(broken, tmp_path, capsys):
    dst = tmp_path / "cli.zarr"
    code = main_for_tests(["convert", str(broken), str(dst), "--workers", "0", "--quiet", "--effort", "1e-6", "--keep-bits", "18"])
    out = capsys.readouterr().out
    assert code == 1
    assert "5 converted" in out and "3 failed" in out and "split" in out and "generalization" in out
    m = st.open_store(dst).manifest
    assert (m.filter(pl.col("status") == "ok")["param_keep_bits"] == 18).all()
    assert main_for_tests(["validate", str(dst)]) == 0
    assert "ok: no problems" in capsys.readouterr().out
    assert main_for_tests(["info", str(dst)]) == 0
    out = capsys.readouterr().out
    assert "sessions: 5 ok, 3 failed, 1 skipped" in out and "hours" in out and "p95" in out
    # bad input: a clear message, exit 2, no traceback
    assert main_for_tests(["convert", str(tmp_path / "nowhere"), str(dst), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "nowhere" in err and "Traceback" not in err
    assert main_for_tests(["info", str(tmp_path / "nowhere")]) == 2
    assert main_for_tests(["convert", str(broken), str(dst), "--quiet", "--tausmooth", "-1"]) == 2
    assert "tausmooth" in capsys.readouterr().err


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS])
def test_a_full_or_read_only_destination_stops_the_run_and_fails_no_session(dataset, tmp_path, monkeypatch, capsys, err):
    """The destination's fault is said once, the run stops, the sessions not converted
    stay pending (not failed), and a rerun with space finishes them."""
    import e2t.store as st_mod

    dst = tmp_path / "store.zarr"
    real = st_mod.write_session
    calls = {"n": 0}

    def full_after_one(loc, payload):
        calls["n"] += 1
        if calls["n"] > 1:
            raise OSError(err, os.strerror(err), str(dst / "sessions" / payload.name / "emg" / "c" / "0"))
        return real(loc, payload)

    monkeypatch.setattr(st_mod, "write_session", full_after_one)
    rep = convert(dataset, dst, workers=0, progress=False)
    assert rep.failed == 0 and rep.converted == 1 and rep.pending == 4 and rep.exit_code == 1
    assert ("is full" if err == errno.ENOSPC else "is read-only") in rep.stopped and str(dst) in rep.stopped
    assert calls["n"] == 2  # stopped at the first fault, not tried session after session
    m = st.open_store(dst).manifest
    assert sorted(m["status"].to_list()) == ["ok"] + ["pending"] * 4
    assert "stopped: the destination" in rep.table()
    monkeypatch.setattr(st_mod, "write_session", real)
    again = convert(dataset, dst, workers=0, progress=False)
    assert again.exit_code == 0 and again.converted == 4 and again.up_to_date == 1


def test_free_space_is_compared_with_the_selection_before_converting(dataset, tmp_path, monkeypatch, capsys):
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**6, 10**6 - 1000, 1000))
    rep = convert(dataset, tmp_path / "store.zarr", workers=0, progress=False, limit=1)
    assert rep.exit_code == 0
    err = capsys.readouterr().err
    assert "need about" in err and "GB free" in err and "the run will stop when the disk is full" in err
