"""The loader under faults, injected the way a user meets them: damaged shards, corrupt
bytes, a hostile manifest or zarr.json, HTTP servers that fail, hang, redirect or ignore
byte ranges, and a reconvert while a reader is open. Never zeros, never values that are
not in the store: the right values or a LoaderError naming session, array and chunk."""

from __future__ import annotations

import functools
import http.server
import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from conftest import RangeHandler
import e2t.store.layout
from e2t.convert.driver import convert
from e2t.errors import E2TError, LoaderError
from e2t.loader import WindowDataset

FIELDS = ("emg", "joint_angles", "ctrl", "no_ik_failure")
EMPTY = (1 << 64) - 1


@pytest.fixture(scope="module")
def small_chunks(synth_dir, tmp_path_factory):
    """Two sessions converted with chunks of 2,048 samples / 512 frames: several chunks
    per shard (the default is one for 3 s sessions)."""
    dst = tmp_path_factory.mktemp("faults") / "store.zarr"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(e2t.store.layout, "CHUNK_SAMPLES", 2048)
        mp.setattr(e2t.store.layout, "CHUNK_FRAMES", 512)
        assert convert(synth_dir, dst, limit=2, workers=0, progress=False).failed == 0
    return dst


@pytest.fixture
def store(small_chunks, tmp_path) -> Path:
    dst = tmp_path / "store.zarr"
    shutil.copytree(small_chunks, dst)
    return dst


def _shard(store: Path, session: str, array: str = "emg") -> Path:
    return store / "sessions" / session / array / "c" / "0" / "0"


def _index(shard: Path, n: int) -> tuple[bytearray, int]:
    raw = bytearray(shard.read_bytes())
    return raw, len(raw) - 16 * n - 4


def _n_chunks(store: Path, session: str, array: str = "emg") -> int:
    meta = json.loads((store / "sessions" / session / array / "zarr.json").read_text())
    return -(-meta["shape"][0] // meta["codecs"][0]["configuration"]["chunk_shape"][0])


def _crc(b: bytes) -> int:
    import google_crc32c  # zarr-python's own CRC32C: an independent oracle

    return int(google_crc32c.value(bytes(b)))


def _first(ds: WindowDataset, session: str) -> int:
    return int(np.flatnonzero(np.array(ds.sessions)[ds.index_session] == session)[0])


def test_crc32c_matches_an_independent_implementation():
    from e2t import _core

    rng = np.random.default_rng(0)
    for n in (0, 1, 3, 4, 7, 64, 1000, 1 << 16):
        b = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert _core.crc32c(b) == _crc(b)
    assert _core.crc32c(b"123456789") == 0xE3069283


def test_every_chunk_is_checksummed_and_read_back_equal(store):
    """The store's chains end in crc32c; the loader's values equal zarr-python's (which
    verifies the same checksums itself)."""
    import zarr

    ds = WindowDataset(store, window=1000, fields=FIELDS)
    name = ds.sessions[0]
    meta = json.loads((store / "sessions" / name / "emg" / "zarr.json").read_text())
    assert meta["codecs"][0]["configuration"]["codecs"][-1]["name"] == "crc32c"
    z = zarr.open_array(store / "sessions" / name / "emg", mode="r")[:]
    i = _first(ds, name)
    w = ds[i]
    np.testing.assert_array_equal(w["emg"], z[w["start"] : w["start"] + 1000].T)


@pytest.mark.parametrize("fault", ["deleted", "emptied", "truncated", "short"])
def test_a_damaged_shard_is_an_error_naming_it(store, fault):
    ds = WindowDataset(store, window=1000, fields=FIELDS, decode="chunk")
    name = ds.sessions[1]
    shard = _shard(store, name)
    raw = shard.read_bytes()
    if fault == "deleted":
        shard.unlink()
    elif fault == "emptied":
        shard.write_bytes(b"")
    elif fault == "truncated":  # shorter than its index
        shard.write_bytes(raw[:40])
    else:  # the data cut, the index kept: chunks point past the file
        n = _n_chunks(store, name)
        shard.write_bytes(raw[:100] + raw[len(raw) - 16 * n - 4 :])
    with pytest.raises(LoaderError, match=rf"session '{name}', array 'emg'.*shard 0") as e:
        ds[_first(ds, name)]
    assert {"deleted": "missing", "emptied": "less than its", "truncated": "less than its", "short": "outside the shard"}[fault] in str(e.value)


def test_a_never_written_chunk_is_an_error_not_a_fill(store):
    """A slot the index marks empty (a store whose writer skipped a chunk): the index's
    checksum made right, so only the rule 'every chunk is written' catches it."""
    ds = WindowDataset(store, window=500, stride=500, fields=("emg",))
    name = ds.sessions[0]
    shard = _shard(store, name)
    n = _n_chunks(store, name)
    raw, at = _index(shard, n)
    idx = np.frombuffer(bytes(raw[at : at + 16 * n]), dtype="<u8").copy().reshape(n, 2)
    idx[1] = EMPTY
    raw[at : at + 16 * n] = idx.tobytes()
    raw[-4:] = _crc(bytes(raw[at : at + 16 * n])).to_bytes(4, "little")
    shard.write_bytes(bytes(raw))
    starts = ds.index_start[np.array(ds.sessions)[ds.index_session] == name]
    k = int(np.flatnonzero((starts >= 2048) & (starts < 3000))[0]) + _first(ds, name)
    with pytest.raises(LoaderError, match=rf"'{name}', array 'emg', chunk 1: not in the store"):
        ds[k]


def test_a_swapped_shard_index_is_caught_by_its_crc32c(store):
    ds = WindowDataset(store, window=1000, fields=("emg",))
    name = ds.sessions[0]
    shard = _shard(store, name)
    n = _n_chunks(store, name)
    assert n >= 2
    raw, at = _index(shard, n)
    a, b = bytes(raw[at : at + 16]), bytes(raw[at + 16 : at + 32])
    raw[at : at + 16], raw[at + 16 : at + 32] = b, a
    shard.write_bytes(bytes(raw))
    with pytest.raises(LoaderError, match=rf"'{name}', array 'emg'.*shard 0: the shard index does not match its CRC32C"):
        ds[_first(ds, name)]


@pytest.mark.parametrize("decode", ["chunk", "window"])
def test_a_corrupt_chunk_byte_is_caught_by_its_crc32c(store, decode):
    ds = WindowDataset(store, window=1000, fields=("emg",), decode=decode)
    name = ds.sessions[0]
    shard = _shard(store, name)
    n = _n_chunks(store, name)
    raw, at = _index(shard, n)
    off, nb = np.frombuffer(bytes(raw[at + 16 : at + 32]), dtype="<u8")  # chunk 1
    raw[int(off) + int(nb) // 2] ^= 0x10  # one bit in the middle of the compressed bytes
    shard.write_bytes(bytes(raw))
    starts = ds.index_start[np.array(ds.sessions)[ds.index_session] == name]
    k = int(np.flatnonzero((starts >= 2048) & (starts + 1000 <= 4096))[0]) + _first(ds, name)
    with pytest.raises(LoaderError, match=rf"'{name}', array 'emg', chunk 1: its bytes do not match their CRC32C"):
        ds[k]
    # without verification, the loader would have decoded it (the cost the check removes)
    unchecked = WindowDataset(store, window=1000, fields=("emg",), decode=decode, verify_checksums=False)
    try:
        unchecked[k]
    except LoaderError as e:
        assert "CRC32C" not in str(e)


def test_fast_layout_chunks_are_verified_once(synth_dir, tmp_path):
    """Uncompressed mapped chunks (`--layout fast`): a flipped byte is caught on first
    use; a verified chunk is not hashed again (the cost stays that of one pass)."""
    dst = tmp_path / "fast.zarr"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(e2t.store.layout, "CHUNK_SAMPLES", 2048)
        assert convert(synth_dir, dst, limit=1, workers=0, progress=False, layout="fast").failed == 0
    ds = WindowDataset(dst, window=500, stride=500, fields=("emg",))
    name = ds.sessions[0]
    first = ds.read_batch(range(len(ds)))["emg"].copy()
    arr = ds.array(name, "emg")
    assert arr.raw_f32 and arr.chunk_crc and len(arr.verified) == arr.n_chunks
    calls = []
    import e2t.store.shards as shards

    orig = shards.crc32c
    shards.crc32c = lambda b: calls.append(len(b)) or orig(b)
    try:
        np.testing.assert_array_equal(ds.read_batch(range(len(ds)))["emg"], first)
    finally:
        shards.crc32c = orig
    assert calls == []
    shard = _shard(dst, name)
    meta = json.loads((dst / "sessions" / name / "emg" / "zarr.json").read_text())
    n = -(-meta["shape"][0] // meta["codecs"][0]["configuration"]["chunk_shape"][0])
    raw, at = _index(shard, n)
    off = int(np.frombuffer(bytes(raw[at : at + 8]), dtype="<u8")[0])
    raw[off + 100] ^= 1
    shard.write_bytes(bytes(raw))
    with pytest.raises(LoaderError, match=rf"'{name}', array 'emg', chunk 0: its bytes do not match their CRC32C"):
        WindowDataset(dst, window=500, stride=500, fields=("emg",))[0]


# -- the manifest and zarr.json, hostile ---------------------------------------------


def _edit_manifest(store: Path, fn) -> None:
    p = store / "manifest.parquet"
    fn(pl.read_parquet(p)).write_parquet(p)


def test_a_session_name_outside_the_store_is_refused(store):
    outside = store.parent / "x"
    shutil.copytree(store / "sessions" / pl.read_parquet(store / "manifest.parquet")["filename"][0], outside)
    _edit_manifest(store, lambda df: df.with_columns(pl.when(pl.int_range(pl.len()) == 0).then(pl.lit("../../x")).otherwise(pl.col("filename")).alias("filename")))
    with pytest.raises(E2TError, match=r"\.\./\.\./x"):
        WindowDataset(store, window=500)


@pytest.mark.parametrize("samples", [2**40, "longer"])
def test_manifest_lengths_are_checked_against_the_arrays(store, samples):
    df = pl.read_parquet(store / "manifest.parquet")
    name = df["filename"][0]
    n = 2**40 if samples == 2**40 else int(df["samples"][0]) + 5000
    _edit_manifest(store, lambda d: d.with_columns(pl.when(pl.col("filename") == name).then(pl.lit(n, pl.Int64)).otherwise(pl.col("samples")).cast(d["samples"].dtype).alias("samples")))
    if samples == 2**40:  # refused before any index is built (Rust would have aborted)
        with pytest.raises(LoaderError, match=rf"{name}.*{n} samples"):
            WindowDataset(store, window=500, skip_invalid=False)
        return
    with pytest.warns(UserWarning, match=rf"left out: {name} \(the manifest says {n} samples and \d+ frames, its marker {n - 5000} and"):
        ds = WindowDataset(store, window=500, skip_invalid=False, fields=("emg",))
    assert name not in ds.sessions  # the marker is the authority: never 5,000 samples that are not there


def test_an_incomplete_session_is_left_out_with_a_warning(store):
    df = pl.read_parquet(store / "manifest.parquet")
    name = df["filename"][0]
    marker = store / "sessions" / name / "zarr.json"
    meta = json.loads(marker.read_text())
    meta["attributes"]["e2t"]["complete"] = False
    marker.write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match=rf"left out: {name} \(its group is missing or incomplete"):
        ds = WindowDataset(store, window=500)
    assert name not in ds.sessions and len(ds.sessions) == df.height - 1 and len(ds) > 0


def _restamp(store, name: str, array: str) -> None:
    """Record an edited array document's SHA-256 in its session's marker, as a hostile
    store that is consistent with itself would."""
    import hashlib

    mp = store / "sessions" / name / "zarr.json"
    doc = json.loads(mp.read_text())
    doc["attributes"]["e2t"]["array_meta_sha256"][array] = hashlib.sha256((store / "sessions" / name / array / "zarr.json").read_bytes()).hexdigest()
    mp.write_text(json.dumps(doc))


def test_a_huge_declared_chunk_is_refused_before_allocation(store):
    name = pl.read_parquet(store / "manifest.parquet")["filename"][0]
    p = store / "sessions" / name / "emg" / "zarr.json"
    meta = json.loads(p.read_text())
    meta["chunk_grid"]["configuration"]["chunk_shape"][0] = 2**30
    meta["codecs"][0]["configuration"]["chunk_shape"][0] = 2**30
    p.write_text(json.dumps(meta))
    ds = WindowDataset(store, window=500, fields=("emg",))
    with pytest.raises(LoaderError, match=rf"'{name}', array 'emg': zarr.json is not the document written with this session"):
        ds[_first(ds, name)]
    _restamp(store, name, "emg")  # a store whose marker agrees with the hostile document: the loader's own bounds
    ds = WindowDataset(store, window=500, fields=("emg",))
    with pytest.raises(LoaderError, match=rf"'{name}', array 'emg': declared chunks .* larger than the loader's bound"):
        ds[_first(ds, name)]
    meta["data_type"] = "complex64"
    p.write_text(json.dumps(meta))
    _restamp(store, name, "emg")
    with pytest.raises(LoaderError, match=r"unknown data type 'complex64'"):
        WindowDataset(store, window=500, fields=("emg",))[_first(ds, name)]


# -- HTTP servers that misbehave --------------------------------------------------------


def _make_server(root: Path, mode: str = "ok", *, ranges: bool = True, redirect_to: int | None = None, life: float = 60):
    """A threaded static server on 127.0.0.1 (byte ranges honoured unless `ranges` is
    False) whose data files (``/c/``) fail as `mode` says; it stops by itself after
    `life` seconds. Returns its URL, the paths asked for, and a function that stops it."""
    hits: list[str] = []
    stop = threading.Event()

    class Handler(RangeHandler):
        def send_head(self):
            hits.append(self.path)
            data = "/c/" in self.path
            if data and mode == "500":
                self.send_error(500, "injected")
                return None
            if data and mode == "hang":
                stop.wait(life)
                return None
            if data and mode == "redirect":
                self.send_response(302)
                self.send_header("Location", f"http://127.0.0.1:{redirect_to}{self.path}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return None
            if not ranges:  # a server that ignores Range: whole files
                return http.server.SimpleHTTPRequestHandler.send_head(self)
            return super().send_head()

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(root)))
    srv.daemon_threads = True
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    timer = threading.Timer(life, lambda: (stop.set(), srv.shutdown()))
    timer.daemon = True
    timer.start()

    def close():
        stop.set()
        timer.cancel()
        srv.shutdown()
        srv.server_close()

    return f"http://127.0.0.1:{srv.server_address[1]}", hits, close


def test_http_500_on_a_data_file_is_retried_then_an_error(store):
    pytest.importorskip("aiohttp")
    url, hits, close = _make_server(store, "500")
    try:
        ds = WindowDataset(url, window=500, fields=("emg",), retries=2, timeout=(5, 5))
        name = ds.sessions[0]
        with pytest.raises(LoaderError, match=rf"'{name}', array 'emg'.*shard 0.*failed 3 times.*HTTP 500"):
            ds[0]
        assert sum("/emg/c/" in h for h in hits) == 3  # the first try and 2 retries
    finally:
        close()


def test_a_hung_server_times_out(store):
    pytest.importorskip("aiohttp")
    url, _, close = _make_server(store, "hang", life=30)
    try:
        ds = WindowDataset(url, window=500, fields=("emg",), retries=1, timeout=(2, 1))
        t = time.monotonic()
        with pytest.raises(LoaderError, match=r"array 'emg'.*failed 2 times.*Timeout"):
            ds[0]
        assert time.monotonic() - t < 10  # 2 tries of 1 s and a 0.5 s pause
    finally:
        close()


def test_redirects_leave_the_origin_only_when_allowed(store):
    pytest.importorskip("aiohttp")
    other, other_hits, close_b = _make_server(store, "ok")
    url, _, close_a = _make_server(store, "redirect", redirect_to=int(other.rsplit(":", 1)[1]))
    try:
        ds = WindowDataset(url, window=500, fields=("emg",), retries=0)
        with pytest.raises(LoaderError, match=r"refused: another origin"):
            ds[0]
        assert not any("/c/" in h for h in other_hits)
        ok = WindowDataset(url, window=500, fields=("emg",), redirects="any")
        np.testing.assert_array_equal(ok[0]["emg"], WindowDataset(store, window=500, fields=("emg",))[0]["emg"])
    finally:
        close_a()
        close_b()


def test_a_server_ignoring_range_requests_is_named(store):
    pytest.importorskip("aiohttp")
    url, _, close = _make_server(store, "ok", ranges=False)  # as python -m http.server
    try:
        ds = WindowDataset(url, window=500, fields=("emg",))
        with pytest.raises(LoaderError, match=r"the server ignores Range requests"):
            ds[0]
    finally:
        close()


# -- a reconvert while a reader is open ---------------------------------------------------


def test_a_reader_open_across_a_reconvert_never_mixes_versions(small_chunks, synth_dir, tmp_path):
    dst = tmp_path / "store.zarr"
    shutil.copytree(small_chunks, dst)
    fields = ("ctrl", "emg")
    opened = WindowDataset(dst, window=500, stride=500, fields=fields)  # manifest read, nothing else
    reading = WindowDataset(dst, window=500, stride=500, fields=fields, cache_mb=0.01)  # re-reads go to the files
    before = reading.read_batch(range(len(reading)))  # sessions opened, shards mapped
    before = {k: v.copy() for k, v in before.items() if isinstance(v, np.ndarray)}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(e2t.store.layout, "CHUNK_SAMPLES", 2048)
        mp.setattr(e2t.store.layout, "CHUNK_FRAMES", 512)
        assert convert(synth_dir, dst, limit=2, workers=0, progress=False, preset="paper").failed == 0
    after = WindowDataset(dst, window=500, stride=500, fields=fields).read_batch(range(len(reading)))
    assert not np.allclose(after["ctrl"], before["ctrl"])  # the new version differs
    with pytest.raises(LoaderError, match=r"the store changed"):
        opened[0]
    # a reader that had the session open keeps the version it opened (its maps hold
    # the files it checked), bit for bit, though nothing of it is cached
    again = reading.read_batch(range(len(reading)))
    np.testing.assert_array_equal(again["ctrl"], before["ctrl"])
    np.testing.assert_array_equal(again["emg"], before["emg"])
    # a shard map dropped and opened again finds another file: refused
    files = reading.reader.files
    files.maps.clear()
    with pytest.raises(LoaderError, match=r"the store changed"):
        reading.read_batch(range(len(reading)))


def test_remote_defaults_are_bounded_and_picklable():
    """A hung read fails within 60 s by default (timeouts times tries, plus the pauses),
    and the options travel to DataLoader workers."""
    import pickle

    from e2t.store.remote import DEFAULT_RETRIES, DEFAULT_TIMEOUT, http_options

    so = http_options("https://host:8443/store.zarr", {"block_size": 0})
    policy = pickle.loads(pickle.dumps(so))["get_client"].args[0]
    assert (policy.connect, policy.read, policy.retries) == (*DEFAULT_TIMEOUT, DEFAULT_RETRIES)
    assert policy.origin == ("https", "host", 8443) and policy.worst_case_s() == 46.5 <= 60
    assert http_options("/local/store.zarr", None) is None  # not HTTP: untouched
    with pytest.raises(ValueError, match="redirects"):
        http_options("http://h/s", None, redirects="sometimes")


# -- one remote client: open_store, info and validate have the loader's bounds -------


def _misbehaving(root: Path, mode: str, life: float = 30):
    """A server on `root` whose every answer misbehaves as `mode` says: ``hang`` (never
    answers), ``gzip`` (compresses whatever it was asked), ``length`` (a Content-Length
    longer than the body)."""
    import gzip

    stop = threading.Event()

    class Handler(RangeHandler):
        def send_head(self):
            if mode == "hang":
                stop.wait(life)
                return None
            path = self.translate_path(self.path)
            if not os.path.isfile(path):
                return super().send_head()
            body = open(path, "rb").read()  # noqa: SIM115
            out = gzip.compress(body) if mode == "gzip" else body
            self.send_response(200)
            self.send_header("Content-Type", "application/octet-stream")
            if mode == "gzip":
                self.send_header("Content-Encoding", "gzip")
            self.send_header("Content-Length", str(len(out) + (100 if mode == "length" else 0)))
            self.end_headers()
            self.wfile.write(out)
            self.close_connection = True
            return None

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(root)))
    srv.daemon_threads = True
    threading.Thread(target=srv.serve_forever, daemon=True).start()

    def close():
        stop.set()
        srv.shutdown()
        srv.server_close()

    return f"http://127.0.0.1:{srv.server_address[1]}", close


@pytest.mark.parametrize("mode, match", [("hang", "failed 1 times .*Timeout"), ("gzip", r"Content-Encoding: gzip"), ("length", "failed 1 times .*reading the body")])
def test_open_store_info_and_validate_over_http_use_the_loaders_bounds(store, mode, match, capsys):
    """A hung server, one that compresses its answers, one whose Content-Length lies:
    `open_store`, `e2t info` and `e2t validate` end with RemoteError / one line, in
    bounded time (here 1 s timeouts, no retries, through the caller's client_kwargs)."""
    pytest.importorskip("aiohttp")
    import aiohttp

    from e2t.cli import main
    from e2t.errors import RemoteError
    from e2t.store import open_store

    url, close = _misbehaving(store, mode)
    try:
        opts = {"client_kwargs": {"timeout": aiohttp.ClientTimeout(total=None, sock_connect=1, sock_read=1)}}
        import e2t.store.remote as remote

        t0 = time.monotonic()
        with pytest.raises((RemoteError, E2TError), match=match):
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(remote, "DEFAULT_RETRIES", 0)
                open_store(url, storage_options=opts)
        assert time.monotonic() - t0 < 10
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(remote, "DEFAULT_RETRIES", 0)
            mp.setattr(remote, "DEFAULT_TIMEOUT", (1.0, 1.0))
            for argv in (["info", url], ["validate", url]):
                t0 = time.monotonic()
                rc = main(argv)
                out = capsys.readouterr()
                assert rc in (1, 2) and "Traceback" not in out.err and time.monotonic() - t0 < 10, (argv, out)
    finally:
        close()
