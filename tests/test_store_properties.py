"""Property tests of the readers' guarantee (docs/store.md, "What is guaranteed"): after
any edit of a store -- any JSON field of any ``zarr.json`` (a session's marker, an
array's document, the groups'), any byte range of any chunk or shard file, any cell of
the manifest, an array moved between sessions -- every reader either returns exactly
the values that were converted or raises `StoreError` / `LoaderError`. Never other
values, never a traceback from deep inside.

Hypothesis draws the edits, with a fixed seed (``derandomize``) so that CI sees the
same cases every run; ``E2T_PROPERTY_EXAMPLES=2000`` runs more (and random ones)."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as hs  # noqa: E402
from test_store_faults import make_dataset, stem  # noqa: E402

from e2t import store as st  # noqa: E402
from e2t.convert.driver import convert  # noqa: E402
from e2t.errors import E2TError  # noqa: E402
from e2t.loader import WindowDataset  # noqa: E402

EXAMPLES = int(os.environ.get("E2T_PROPERTY_EXAMPLES", "60"))
SETTINGS = settings(
    max_examples=EXAMPLES,
    derandomize="E2T_PROPERTY_EXAMPLES" not in os.environ,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)
FIELDS = ("emg", "joint_angles", "ctrl", "act", "tendon_valid")
WINDOW = 200
STORE_ARRAYS = ("emg", "joint_angles", "ik_valid", "tendon/ctrl", "tendon/act", "tendon/joint_angles", "tendon/valid")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """Two sessions of different content (so that a moved array shows), converted once,
    and what each reader returns from the untouched store."""
    root = tmp_path_factory.mktemp("prop")
    rng = np.random.default_rng(3)

    def vary(rec):
        rec["emg"] += rng.normal(scale=1e-3, size=rec["emg"].shape).astype(rec["emg"].dtype)

    src = make_dataset(root / "src", [stem(0), stem(1)], n=800, mutate=vary)
    dst = root / "s.zarr"
    assert convert(src, dst, workers=0, progress=False).exit_code == 0
    store = {n: {a: np.asarray(_read(st.open_store(dst).session(n), a)) for a in STORE_ARRAYS} for n in (stem(0), stem(1))}
    ds = WindowDataset(dst, window=WINDOW, stride=WINDOW, skip_invalid=False, fields=FIELDS)
    windows = {}
    for i in range(len(ds)):
        w = ds[i]
        windows[(ds.sessions[int(ds.index_session[i])], int(ds.index_start[i]))] = {f: np.asarray(w[f]) for f in FIELDS}
    assert len(windows) >= 6
    return _Base(dst, store, windows)


class _Base(tuple):
    """(store, its arrays, its windows), shown briefly in Hypothesis's reports."""

    def __new__(cls, *parts):
        return super().__new__(cls, parts)

    def __repr__(self) -> str:
        return f"<the converted store {self[0]}>"


def _files(dst: Path) -> tuple[list[Path], list[Path]]:
    docs = sorted(p for p in dst.rglob("zarr.json"))
    chunks = sorted(p for p in dst.rglob("*") if p.is_file() and p.name != "zarr.json" and "/c/" in str(p.relative_to(dst).as_posix()) + "/" and p.parent.name != "")
    return docs, [c for c in chunks if "c" in c.relative_to(dst).parts]


def _leaves(doc, path=()):
    if isinstance(doc, dict):
        if not doc:
            yield path
        for k, v in doc.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(doc, list):
        if not doc:
            yield path
        for i, v in enumerate(doc):
            yield from _leaves(v, (*path, i))
    else:
        yield path


_VALUES = hs.one_of(
    hs.none(), hs.booleans(), hs.integers(-(2**40), 2**40), hs.sampled_from([0, 1, -1, 2**31, 2**63 - 1]),
    hs.floats(allow_nan=True), hs.text(max_size=12), hs.sampled_from(["int32", "float64", "uint8", "bool", "complex64", "blosc", "crc32c", "end", "start", "C", "F"]),
    hs.lists(hs.integers(-5, 5000), max_size=3),
)  # fmt: skip


def _set(doc, path, value, delete):
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if delete and isinstance(parent, dict):
        del parent[path[-1]]
    elif delete and isinstance(parent, list):
        parent.pop(path[-1])
    else:
        parent[path[-1]] = value


@hs.composite
def edits(draw, dst: Path):
    """One edit of the store at `dst`, applied; returns a description for the report."""
    docs, chunks = _files(dst)
    kind = draw(hs.sampled_from(["json", "json", "json", "bytes", "bytes", "manifest", "move"]))
    if kind == "json":
        p = draw(hs.sampled_from(docs))
        doc = json.loads(p.read_text())
        leaves = list(_leaves(doc))
        path = draw(hs.sampled_from(leaves))
        if not path:
            return f"{p}: nothing to edit"
        delete = draw(hs.booleans()) and draw(hs.booleans())
        value = draw(_VALUES)
        _set(doc, path, value, delete)
        p.write_text(json.dumps(doc))
        return f"{p.relative_to(dst)}: {'deleted' if delete else 'set'} {list(path)} = {value!r}"
    if kind == "bytes":
        p = draw(hs.sampled_from(chunks))
        data = bytearray(p.read_bytes())
        how = draw(hs.sampled_from(["overwrite", "truncate", "flip"]))
        start = draw(hs.integers(0, max(0, len(data) - 1)))
        if how == "truncate":
            data = data[:start]
        elif how == "flip":
            data[start] ^= 1 << draw(hs.integers(0, 7))
        else:
            n = draw(hs.integers(1, 64))
            data[start : start + n] = draw(hs.binary(min_size=n, max_size=n))
        p.write_bytes(bytes(data))
        return f"{p.relative_to(dst)}: {how} at {start}"
    if kind == "manifest":
        df = pl.read_parquet(dst / st.MANIFEST)
        col = draw(hs.sampled_from(["samples", "frames", "write_id", "status", "params_hash", "source_sha256", "stored_bytes", "arrays", "filename", "split", "generalization"]))
        i = draw(hs.integers(0, df.height - 1))
        vals = df[col].to_list()
        if draw(hs.booleans()):
            vals[i], vals[1 - i] = vals[1 - i], vals[i]
            what = "swapped"
        else:
            dtype = df[col].dtype
            vals[i] = draw(hs.integers(0, 2**40)) if dtype.is_integer() else draw(hs.sampled_from(["ok", "failed", "x" * 32, stem(1), "", "../x"]))
            what = f"= {vals[i]!r}"
        df = df.with_columns(pl.Series(col, vals, dtype=df[col].dtype, strict=False))
        df.write_parquet(dst / st.MANIFEST)
        return f"manifest row {i} {col} {what}"
    a = draw(hs.sampled_from(["emg", "joint_angles", "tendon/ctrl", "tendon/act", "ik_valid", "tendon/valid"]))
    x, y = dst / "sessions" / stem(0) / a, dst / "sessions" / stem(1) / a
    tmp = x.with_name(x.name + "-moving")
    x.rename(tmp)
    y.rename(x)
    tmp.rename(y)
    return f"swapped {a} between the sessions"


def _read(session, array: str):
    """An array of a `StoredSession` through its public, checked attributes."""
    if array.startswith("tendon/"):
        return getattr(session.tendon, array.split("/", 1)[1])[...]
    return getattr(session, array)[...]


def _equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def _check_store_reader(dst: Path, want: dict, what: str) -> None:
    try:
        store = st.open_store(dst)
        names = store.sessions()
    except E2TError:
        return
    for n in names:  # the manifest's index: a name it lists that was never converted must be refused
        try:
            s = store.session(n)
            assert n in want, f"{what}: Store.session({n!r}) opened a session that was never converted"
            for a in STORE_ARRAYS:
                got = _read(s, a)
                assert _equal(got, want[n][a]), f"{what}: Store.session({n!r}) returned other values for {a}"
        except E2TError:
            continue


def _check_loader(dst: Path, want: dict, what: str) -> None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = WindowDataset(dst, window=WINDOW, stride=WINDOW, skip_invalid=False, fields=FIELDS)
    except E2TError:
        return
    for i in range(len(ds)):
        key = (ds.sessions[int(ds.index_session[i])], int(ds.index_start[i]))
        try:
            w = ds[i]
        except E2TError:
            continue
        assert key in want, f"{what}: the loader made a window {key} that the store never had"
        for f in FIELDS:
            assert _equal(w[f], want[key][f]), f"{what}: window {key} field {f} differs from what was converted"


@SETTINGS
@given(data=hs.data())
def test_after_any_edit_readers_return_the_converted_values_or_an_error(base, data):
    dst0, store_values, windows = base
    with tempfile.TemporaryDirectory() as tmp:
        dst = Path(tmp) / "s.zarr"
        shutil.copytree(dst0, dst)
        what = [data.draw(edits(dst)) for _ in range(data.draw(hs.integers(1, 2)))]
        _check_store_reader(dst, store_values, "; ".join(what))
        _check_loader(dst, windows, "; ".join(what))
