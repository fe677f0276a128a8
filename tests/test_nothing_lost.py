"""Nothing lost, by construction (docs/store.md, "What is guaranteed"): e2t deletes only
what it made, and only a complete newer version replaces a converted session, whatever
the manifest says. The probes that lost data before, each as a user meets it."""

from __future__ import annotations

import shutil

import numpy as np

import polars as pl
import pytest
from test_store_faults import _group_bytes, make_dataset, marker, row, stem

from e2t import store as st
from e2t.convert.driver import convert, validate
from e2t.errors import ConvertError


@pytest.fixture
def two(tmp_path):
    src = make_dataset(tmp_path / "src", [stem(0), stem(1)])
    dst = tmp_path / "s.zarr"
    rep = convert(src, dst, workers=0, progress=False)
    assert rep.converted == 2 and rep.exit_code == 0, rep.table()
    return src, dst


def _tree(p):
    return sorted((str(f.relative_to(p)), f.read_bytes()) for f in p.rglob("*") if f.is_file())


def test_overwrite_refuses_a_destination_holding_the_source(two):
    src, dst = two
    raw = dst / "raw"
    shutil.copytree(src, raw)  # the raw data beside its conversion: a natural layout
    before = _tree(raw)
    with pytest.raises(ConvertError, match=r"--overwrite refused: the source .*raw is inside the destination"):
        convert(raw, dst, workers=0, progress=False, overwrite=True)
    assert _tree(raw) == before
    assert validate(dst).ok


def test_overwrite_refuses_a_destination_inside_the_source_or_equal_to_it(two, tmp_path):
    src, dst = two
    inner = src / "out.zarr"
    assert convert(src, inner, workers=0, progress=False, limit=1).converted == 1
    with pytest.raises(ConvertError, match="the destination is inside the source"):
        convert(src, inner, workers=0, progress=False, overwrite=True, limit=1)
    assert (inner / "manifest.parquet").exists() and all((src / f"{stem(k)}.hdf5").exists() for k in (0, 1))


@pytest.mark.parametrize("where", ["notes.txt", "sessions/my-analysis/result.csv", "sessions/plots.png"])
def test_overwrite_refuses_a_store_holding_what_e2t_did_not_make_naming_it(two, where):
    src, dst = two
    f = dst / where
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text("keep me")
    before = _tree(dst)
    with pytest.raises(ConvertError, match=r"--overwrite refused: the store holds what e2t did not make \(.*" + where.split("/")[-1 if where.count("/") < 2 else 1]):
        convert(src, dst, workers=0, progress=False, overwrite=True)
    assert _tree(dst) == before


def test_overwrite_of_e2ts_own_store_with_leftovers_of_a_killed_run_goes_ahead(two):
    """A removal stopped half way (a group without its zarr.json) and temporary names are
    e2t's: they do not block --overwrite."""
    src, dst = two
    (dst / "sessions" / stem(1) / "zarr.json").unlink()
    (dst / "sessions" / ".e2t-new-0123abcd").mkdir()
    (dst / "manifest.parquet.tmp-0123456789ab").write_bytes(b"half")
    rep = convert(src, dst, workers=0, progress=False, overwrite=True)
    assert rep.converted == 2 and validate(dst).ok


@pytest.mark.parametrize("manifest", ["stale", "lost", "garbage"])
def test_a_failed_rerun_never_removes_a_complete_version_whatever_the_manifest_says(two, manifest):
    """A run killed just after it swapped a session's new version in (its manifest not yet
    written), or a lost or damaged manifest, then a rerun that fails: the session's
    complete version stays, byte for byte, and the manifest describes it again."""
    src, dst = two
    old_manifest = (dst / st.MANIFEST).read_bytes()
    assert convert(src, dst, workers=0, progress=False, keep_bits=12).converted == 2
    name = stem(0)
    before, m12 = _group_bytes(dst, name), marker(dst, name)
    if manifest == "stale":
        (dst / st.MANIFEST).write_bytes(old_manifest)  # as if killed before the manifest was written
    elif manifest == "lost":
        (dst / st.MANIFEST).unlink()
    else:
        (dst / st.MANIFEST).write_bytes(b"PAR1 not parquet")
    rep = convert(src, dst, workers=0, progress=False, sessions=[name], compute="test_store_faults:failing_compute")
    assert rep.exit_code == 1 and [n for n, _ in rep.kept_failed] == [name], rep.table()
    assert _group_bytes(dst, name) == before
    r = row(dst, name)
    assert r["status"] == "ok" and r["params_hash"] == m12["params_hash"] and r["write_id"] == m12["write_id"]
    other = row(dst, stem(1))  # outside the selection: its row rebuilt from its marker too
    assert other["status"] == "ok" and other["params_hash"] == marker(dst, stem(1))["params_hash"]
    assert sorted(st.open_store(dst).sessions()) == [stem(0), stem(1)]
    assert validate(dst).ok


def test_a_manifest_row_saying_ok_without_a_complete_group_is_converted_again(two):
    src, dst = two
    shutil.rmtree(dst / "sessions" / stem(1))
    rep = convert(src, dst, workers=0, progress=False)
    assert rep.converted == 1 and rep.up_to_date == 1, rep.table()
    assert validate(dst).ok


def test_the_lock_file_and_an_empty_store_are_not_foreign(tmp_path):
    loc = st.Location(str(tmp_path / "e.zarr"))
    with st.store_lock(loc):
        st.create_root(loc)
    assert st.foreign_entries(loc) == []
    (tmp_path / "e.zarr" / "x").write_text("")
    assert st.foreign_entries(loc) == ["x"]
    assert pl.read_parquet(tmp_path / "e.zarr" / st.MANIFEST).height == 0


# ---------------------------------------------------------------------------
# the marker is the readers' authority


def _edit_array_meta(dst, name, array, change):
    import json

    p = dst / "sessions" / name / array / "zarr.json"
    doc = json.loads(p.read_text())
    change(doc)
    p.write_text(json.dumps(doc))


def _readers_refuse(dst, name, match):
    import warnings

    from e2t.loader import WindowDataset
    from e2t.errors import LoaderError

    with pytest.raises(st.StoreError, match=match):
        s = st.open_store(dst).session(name)
        s.emg[...]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = WindowDataset(dst, window=200, skip_invalid=False, fields=("emg", "ctrl"))
    if name in ds.sessions:
        k = ds.sessions.index(name)
        i = int(np.flatnonzero(ds.index_session == k)[0])
        with pytest.raises(LoaderError, match=match):
            ds[i]


def test_an_arrays_data_type_edited_is_refused_by_every_reader(two):
    _, dst = two
    _edit_array_meta(dst, stem(0), "emg", lambda d: d.update(data_type="int32"))
    _readers_refuse(dst, stem(0), "data type int32 in zarr.json|not the document written")


def test_samples_grown_in_the_manifest_and_the_arrays_are_refused(two):
    """The manifest's samples and the arrays' shape grown by 8,000 rows, the marker
    untouched: no reader returns the 8,000 rows (they are not there)."""
    _, dst = two
    df = pl.read_parquet(dst / st.MANIFEST)
    n = int(df.filter(pl.col("filename") == stem(0))["samples"][0])
    df = df.with_columns(pl.when(pl.col("filename") == stem(0)).then(pl.lit(n + 8000)).otherwise(pl.col("samples")).cast(df["samples"].dtype).alias("samples"))
    df.write_parquet(dst / st.MANIFEST)
    for a in ("emg", "joint_angles", "ik_valid", "time"):
        if (dst / "sessions" / stem(0) / a).exists():
            _edit_array_meta(dst, stem(0), a, lambda d: d.update(shape=[d["shape"][0] + 8000, *d["shape"][1:]]))
    with pytest.raises(st.StoreError, match=rf"the manifest says {n + 8000} samples, the session's marker {n}"):
        st.open_store(dst).session(stem(0))
    from e2t.loader import WindowDataset

    with pytest.warns(UserWarning, match=rf"left out: {stem(0)} \(the manifest says {n + 8000} samples"):
        ds = WindowDataset(dst, window=200, skip_invalid=False, fields=("emg",))
    assert stem(0) not in ds.sessions


def test_an_array_swapped_between_sessions_is_refused_by_every_reader(two):
    _, dst = two
    a, b = dst / "sessions" / stem(0) / "emg", dst / "sessions" / stem(1) / "emg"
    tmp = a.with_name("emg-swap")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)
    for name in (stem(0), stem(1)):
        _readers_refuse(dst, name, "not the document written|another session or version")
    assert not validate(dst).ok


def test_a_moved_split_row_is_refused_by_the_readers_and_corrected_by_the_next_run(two):
    """The split comes from the marker: a manifest row moved to another split is not
    served there, and the next convert puts it back."""
    src, dst = two
    df = pl.read_parquet(dst / st.MANIFEST)
    was = df.filter(pl.col("filename") == stem(0))["split"][0]
    other = "test" if was != "test" else "train"
    df.with_columns(pl.when(pl.col("filename") == stem(0)).then(pl.lit(other)).otherwise(pl.col("split")).alias("split")).write_parquet(dst / st.MANIFEST)
    with pytest.raises(st.StoreError, match=rf"the manifest puts it in split '{other}', its marker in '{was}'"):
        st.open_store(dst).session(stem(0))
    from e2t.loader import WindowDataset

    with pytest.warns(UserWarning, match=rf"left out: {stem(0)} \(the manifest puts it in split '{other}'"):
        ds = WindowDataset(dst, other, window=200, skip_invalid=False, fields=("emg",))
    assert stem(0) not in ds.sessions
    rep = convert(src, dst, workers=0, progress=False, sessions=[stem(1)])  # a run of another session
    assert rep.exit_code == 0
    assert row(dst, stem(0))["split"] == was and st.open_store(dst).session(stem(0)).row["split"] == was


def test_metadata_moving_a_session_moves_its_marker_and_its_row(two):
    import csv

    src, dst = two
    rows = list(csv.DictReader((src / "metadata.csv").open()))
    for r in rows:
        if r["filename"] == stem(0):
            r["split"] = "val"
    with (src / "metadata.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    rep = convert(src, dst, workers=0, progress=False)
    assert rep.up_to_date == 2 and rep.converted == 0, rep.table()
    assert marker(dst, stem(0))["row"]["split"] == "val" and row(dst, stem(0))["split"] == "val"
    assert st.open_store(dst).sessions("val") == [stem(0)] and validate(dst).ok


_READERS = r"""
import sys, warnings
warnings.simplefilter("ignore")
from e2t import store as st
from e2t.loader import WindowDataset
from e2t.convert import validate
from e2t.errors import E2TError
dst, name = sys.argv[1], sys.argv[2]
said = []
for what, f in (("Store.session", lambda: [st.open_store(dst).session(name).emg[...]]), ("validate", lambda: validate(dst)),
                ("WindowDataset", lambda: [WindowDataset(dst, window=200, skip_invalid=False, fields=("emg",))[i] for i in range(3)])):
    try:
        r = f()
        said.append(f"{what}: {'problems' if getattr(r, 'ok', True) is False else 'read'}")
    except E2TError as e:
        said.append(f"{what}: {type(e).__name__}")
print("; ".join(said))
"""


@pytest.mark.parametrize("where", ["marker", "manifest", "array document", "shard"])
def test_a_fifo_in_a_store_is_an_error_never_a_read_that_blocks(two, where):
    """Regular files only: a FIFO in place of a store file (opening it for reading would
    wait for a writer forever) is an error naming it, for every reader."""
    import os
    import subprocess
    import sys

    _, dst = two
    g = dst / "sessions" / stem(0)
    target = {"marker": g / "zarr.json", "manifest": dst / st.MANIFEST, "array document": g / "emg" / "zarr.json",
              "shard": next(p for p in (g / "emg" / "c").rglob("*") if p.is_file())}[where]  # fmt: skip
    target.unlink()
    os.mkfifo(target)
    p = subprocess.run([sys.executable, "-c", _READERS, str(dst), stem(0)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    said = p.stdout.strip()
    assert "Store.session: StoreError" in said or "Store.session: LoaderError" in said, said
    assert "validate: read" not in said, said  # an error or problems
