"""The training loader: right windows, right values, picklable, over HTTP."""

from __future__ import annotations

import functools
import http.server
import multiprocessing as mp
import pickle
import threading

import numpy as np
import pytest

from conftest import RangeHandler
import e2t
from e2t.convert.driver import convert
from e2t.loader import WindowDataset, collate
from e2t.store import open_store


@pytest.fixture(scope="module")
def store_dir(synth_dir, tmp_path_factory):
    dst = tmp_path_factory.mktemp("loader") / "store.zarr"
    rep = convert(synth_dir, dst, workers=0, progress=False)
    assert rep.failed == 0
    return dst


def test_windows_are_the_stored_and_source_samples(store_dir, synth_dir):
    ds = WindowDataset(store_dir, window=1000, stride=500)
    assert len(ds) > 0
    src = e2t.open_source(synth_dir)
    for i in (0, len(ds) // 2, len(ds) - 1):
        w = ds[i]
        s = src.read(w["session"])
        t = w["start"]
        np.testing.assert_array_equal(w["emg"], s.emg[t : t + 1000].T)
        np.testing.assert_array_equal(w["joint_angles"], s.joint_angles[t : t + 1000].T)
        assert w["emg"].shape == (16, 1000) and w["emg"].dtype == np.float32
        assert w["no_ik_failure"].all()  # skip_invalid: windows avoid IK failures
        assert s.ik_valid[t : t + 1000].all()


def test_tiling_returns_masks(store_dir):
    ds = WindowDataset(store_dir, window=1000, skip_invalid=False)
    masks = np.stack([ds[i]["no_ik_failure"] for i in range(len(ds))])
    assert (~masks).any() and masks.any()


def test_tendon_fields_on_the_source_samples(store_dir):
    ds = WindowDataset(store_dir, window=800, fields=("ctrl", "act", "tendon_valid", "joint_angles"))
    st = open_store(store_dir)
    w = ds[len(ds) // 3]
    assert w["ctrl"].shape == (39, 800) and w["act"].dtype == np.float32
    assert w["tendon_valid"].all()
    assert np.isfinite(w["act"]).all() and (w["ctrl"] >= 0).all() and (w["ctrl"] <= 1).all()
    t = w["start"]
    frames = st.session(w["session"]).read()["tendon_act"]
    on = np.arange(t, t + 800)
    grid = on[on % 4 == 0]
    np.testing.assert_allclose(w["act"][:, grid - t], frames[grid // 4].T, atol=0.05)
    assert np.abs(w["act"][:, grid - t] - frames[grid // 4].T).mean() < 2e-3
    model = WindowDataset(store_dir, window=800, fields=("act",), tendon_rate="model")[len(ds) // 3]
    assert model["act"].shape[0] == 39 and model["act"].shape[1] == 200


def test_selection_padding_and_jitter(store_dir):
    st = open_store(store_dir)
    test_names = set(st.sessions("test"))
    ds = WindowDataset(store_dir, "test", window=500)
    assert {ds[i]["session"] for i in range(len(ds))} <= test_names
    user = WindowDataset(store_dir, "test", "user", window=500)
    assert 0 < len(user) < len(ds)
    pad = WindowDataset(store_dir, window=500, padding=(100, 50))
    w = pad[0]
    assert w["emg"].shape == (16, 650) and w["window_start"] == w["start"] - 100
    j0 = WindowDataset(store_dir, window=500, jitter=True, seed=3)
    j1 = WindowDataset(store_dir, window=500, jitter=True, seed=3)
    np.testing.assert_array_equal(j0.index_start, j1.index_start)
    j1.set_epoch(1)
    assert not np.array_equal(j0.index_start, j1.index_start)
    with pytest.raises(ValueError, match="unknown field"):
        WindowDataset(store_dir, fields=("emgx",))


def test_batches(store_dir):
    ds = WindowDataset(store_dir, window=500)
    batches = list(ds.batches(7, shuffle=True, seed=0))
    assert sum(len(b["session"]) for b in batches) == len(ds)
    assert batches[0]["emg"].shape == (7, 16, 500)
    assert sorted(s for b in batches for s in b["start"]) == sorted(ds[i]["start"] for i in range(len(ds)))
    assert collate([ds[0], ds[1]])["joint_angles"].shape == (2, 20, 500)


def test_out_of_range_windows_are_named(store_dir):
    """An out-of-range batch names only the offending indices (README's read_batch(range(64))
    on a store of fewer windows)."""
    ds = WindowDataset(store_dir, window=500)
    n = len(ds)
    with pytest.raises(IndexError) as e:
        ds.read_batch(range(n + 3))
    msg = str(e.value)
    assert msg.startswith(f"windows {n}, {n + 1}, {n + 2} out of range:") and f"has {n} windows" in msg and f"{n - 2}" not in msg  # not the in-range ones
    with pytest.raises(IndexError, match=rf"^window {-n - 1} out of range"):
        ds.__getitems__([0, -n - 1, -1])
    with pytest.raises(IndexError, match=r"\(20 in all\)"):
        ds.read_batch(list(range(n, n + 20)))
    assert ds.read_batch([0, -1])["emg"].shape[0] == 2


def _item(ds, i):
    return ds[i]["emg"]


def test_picklable_for_spawned_workers(store_dir):
    ds = WindowDataset(store_dir, window=500)
    ds[0]  # opens files and fills the cache: must not travel
    clone = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(clone[3]["emg"], ds[3]["emg"])
    with mp.get_context("spawn").Pool(2) as pool:
        got = pool.starmap(_item, [(ds, i) for i in range(4)])
    for i, g in enumerate(got):
        np.testing.assert_array_equal(g, ds[i]["emg"])


def test_torch_dataloader(store_dir):
    torch = pytest.importorskip("torch")
    ds = WindowDataset(store_dir, window=500, fields=("emg", "joint_angles", "ctrl", "no_ik_failure"))
    order = torch.randperm(len(ds), generator=torch.Generator().manual_seed(0)).tolist()
    dl = torch.utils.data.DataLoader(ds, batch_size=4, sampler=order, num_workers=2, multiprocessing_context="spawn")
    seen = []
    for k, b in enumerate(dl):  # workers read through __getitems__; the default collate stacks
        idx = order[4 * k : 4 * k + 4]
        assert tuple(b["emg"].shape) == (len(idx), 16, 500) and b["emg"].dtype == torch.float32
        want = collate([ds[i] for i in idx])
        for f in ("emg", "joint_angles", "ctrl", "no_ik_failure"):
            np.testing.assert_array_equal(b[f].numpy(), want[f])
        assert list(b["session"]) == want["session"] and b["start"].tolist() == want["start"]
        seen += idx
    assert sorted(seen) == list(range(len(ds)))


def test_over_http(store_dir):
    pytest.importorskip("aiohttp")
    handler = functools.partial(RangeHandler, directory=str(store_dir))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}"
        remote = WindowDataset(url, window=500, fields=("emg", "joint_angles", "act"))
        local = WindowDataset(store_dir, window=500, fields=("emg", "joint_angles", "act"))
        assert len(remote) == len(local) > 0
        for i in (0, len(local) - 1):
            r, l_ = remote[i], local[i]
            np.testing.assert_array_equal(r["emg"], l_["emg"])
            np.testing.assert_array_equal(r["act"], l_["act"])
    finally:
        server.shutdown()


@pytest.mark.parametrize("layout", ["fast", "blocks"])
def test_over_http_every_read_path(layout, fast_store_dir, blocks_store_dir):
    """Remote chunks are fetched once into the cache and decoded in part or whole (or,
    uncompressed, used as they come): the windows equal the local ones."""
    pytest.importorskip("aiohttp")
    fast_store_dir = fast_store_dir if layout == "fast" else blocks_store_dir
    handler = functools.partial(RangeHandler, directory=str(fast_store_dir))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}"
        fields = ("emg", "joint_angles", "ctrl", "no_ik_failure")
        local = WindowDataset(fast_store_dir, window=700, stride=900, fields=fields, decode="chunk")
        idx = list(range(len(local)))
        want = local.read_batch(idx)
        for decode in ("window", "chunk"):
            remote = WindowDataset(url, window=700, stride=900, fields=fields, decode=decode, threads=2)
            got = remote.read_batch(idx)
            for f in ("emg", "joint_angles", "no_ik_failure"):
                np.testing.assert_array_equal(got[f], want[f], err_msg=f"{decode} {f}")
            np.testing.assert_allclose(got["ctrl"], want["ctrl"], atol=2e-6)
            stats = remote.cache_stats()
            again = remote.read_batch(idx)  # the compressed chunks come from the cache now
            np.testing.assert_array_equal(again["emg"], got["emg"])
            assert remote.cache_stats()["hits"] > stats["hits"]
    finally:
        server.shutdown()


def test_local_shuffle_yields_every_window_once(store_dir):
    ds = WindowDataset(store_dir, window=500, stride=250)
    got = [(n, s) for b in ds.batches(8, pool_chunks=2, seed=1) for n, s in zip(b["session"], b["start"])]
    expect = [(ds.sessions[int(k)], int(t)) for k, t in zip(ds.index_session, ds.index_start)]
    assert sorted(got) == sorted(expect) and len(got) == len(expect)
    assert got != expect  # shuffled
    again = [(n, s) for b in ds.batches(8, pool_chunks=2, seed=1) for n, s in zip(b["session"], b["start"])]
    assert got == again  # deterministic for a seed


# ---------------------------------------------------------------------------
# the read paths: whole-chunk decoding with a cache, partial (block) decoding in Rust


@pytest.fixture(scope="module")
def fast_store_dir(synth_dir, tmp_path_factory):
    """The `fast` layout, in chunks of about 1,000 samples (6 per 3 s session), so that
    windows cross chunks."""
    import e2t.store.layout

    dst = tmp_path_factory.mktemp("loader-fast") / "store.zarr"
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setattr(e2t.store.layout, "CHUNK_SAMPLES", 1024)  # the module array_spec reads it from
        rep = convert(synth_dir, dst, workers=0, progress=False, layout="fast")
    assert rep.failed == 0
    return dst


def test_fast_chunks_are_equal_and_barely_padded():
    from e2t.store import CHUNK_SAMPLES, array_spec

    for rows in (1, 5000, CHUNK_SAMPLES, CHUNK_SAMPLES + 1, 120_000, 1_000_003):
        spec = array_spec("emg", np.zeros((rows, 16), np.float32), "fast")
        chunk, shard = spec["chunks"][0], spec["shards"][0]
        n = -(-rows // chunk)
        assert chunk <= CHUNK_SAMPLES and n == -(-rows // CHUNK_SAMPLES)  # as many chunks as before
        assert shard == n * chunk and shard - rows < n  # padding: less than a row per chunk
        assert [type(c).__name__ for c in spec["compressors"]] == ["Crc32cCodec"]  # uncompressed: only the chunk checksum


@pytest.fixture(scope="module")
def blocks_store_dir(synth_dir, tmp_path_factory):
    """The earlier `fast` layout (EMG and joint angles in Blosc-lz4hc blocks of 8 KiB),
    which stores written before the uncompressed one still have: read in part."""
    import e2t.store.layout

    dst = tmp_path_factory.mktemp("loader-blocks") / "store.zarr"
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setattr(e2t.store.layout, "FAST_CODEC", ("lz4hc", 5))
        rep = convert(synth_dir, dst, workers=0, progress=False, layout="fast")
    assert rep.failed == 0
    return dst


def test_fast_layout_is_plain_zarr_and_recorded(fast_store_dir, blocks_store_dir, synth_dir):
    import json

    import zarr

    st = open_store(fast_store_dir)
    assert set(st.manifest["param_layout"]) == {"fast"}
    name = st.sessions()[0]
    src = e2t.open_source(synth_dir).read(name)
    for f, n_ch in (("emg", 16), ("joint_angles", 20)):
        meta = json.loads((fast_store_dir / "sessions" / name / f / "zarr.json").read_text())
        inner = meta["codecs"][0]["configuration"]["codecs"]
        assert [c["name"] for c in inner] == ["transpose", "bytes", "crc32c"]  # uncompressed, channel-major, checksummed
        shard = fast_store_dir / "sessions" / name / f / "c" / "0" / "0"
        chunks = -(-src.emg.shape[0] // meta["codecs"][0]["configuration"]["chunk_shape"][0])
        assert shard.stat().st_size == chunks * (meta["codecs"][0]["configuration"]["chunk_shape"][0] * n_ch * 4 + 4) + 16 * chunks + 4  # each chunk + its CRC32C, the index
    np.testing.assert_array_equal(zarr.open_group(fast_store_dir / "sessions" / name, mode="r")["emg"][:], src.emg)
    np.testing.assert_array_equal(zarr.open_group(fast_store_dir / "sessions" / name, mode="r")["joint_angles"][:], src.joint_angles)
    meta = json.loads((blocks_store_dir / "sessions" / name / "emg" / "zarr.json").read_text())
    blosc = next(c for c in meta["codecs"][0]["configuration"]["codecs"] if c["name"] == "blosc")["configuration"]
    assert blosc["cname"] == "lz4hc" and blosc["blocksize"] == 8192


@pytest.mark.parametrize("layout", ["compact", "fast", "blocks"])
def test_every_read_path_gives_the_same_windows(layout, store_dir, fast_store_dir, blocks_store_dir, synth_dir):
    path = {"compact": store_dir, "fast": fast_store_dir, "blocks": blocks_store_dir}[layout]
    fields = ("emg", "joint_angles", "no_ik_failure", "act")
    ref = WindowDataset(path, window=3000, stride=1100, fields=fields, decode="chunk")
    assert ref.whole_chunks
    src = e2t.open_source(synth_dir)
    idx = list(range(0, len(ref), 3))
    want = [ref[i] for i in idx]
    for w in want[:4]:  # the reference itself: the source's samples
        s = src.read(w["session"])
        np.testing.assert_array_equal(w["emg"], s.emg[w["start"] : w["start"] + 3000].T)
        np.testing.assert_array_equal(w["joint_angles"], s.joint_angles[w["start"] : w["start"] + 3000].T)
    for kw in ({"decode": "window"}, {"decode": "window", "threads": 2}, {"decode": "chunk", "threads": 2}, {"decode": "chunk", "cache_mb": 0.5}):
        ds = WindowDataset(path, window=3000, stride=1100, fields=fields, **kw)
        batch = ds.read_batch(idx)
        items = ds.__getitems__(idx)
        for j, w in enumerate(want):
            for f in ("emg", "joint_angles", "no_ik_failure"):
                np.testing.assert_array_equal(batch[f][j], w[f], err_msg=f"{kw} {f}")
                np.testing.assert_array_equal(items[j][f], w[f], err_msg=f"{kw} {f}")
            # act brought to 2 kHz: per window (decode="window") or per cached stretch of
            # the session: the same filter, edges apart; inside valid runs they agree
            np.testing.assert_allclose(batch["act"][j], w["act"], atol=2e-6, err_msg=f"{kw} act")
            assert batch["session"][j] == w["session"] and batch["start"][j] == w["start"]
    small = WindowDataset(path, window=3000, stride=1100, fields=fields, decode="chunk", cache_mb=0.5)
    for _ in range(2):  # a cache far below the data: chunks evicted, buffers reused
        for i in idx:
            np.testing.assert_array_equal(small[i]["emg"], want[idx.index(i)]["emg"])


def test_auto_decoding_follows_the_cache_size(store_dir):
    big = WindowDataset(store_dir, window=1000)
    tiny = WindowDataset(store_dir, window=1000, cache_mb=0.01)
    assert big.whole_chunks and not tiny.whole_chunks
    assert tiny.decoded_bytes == big.decoded_bytes > 0


def test_gather_fills_only_a_c_ordered_output():
    """blosc_gather writes each window as a C-ordered block: a Fortran-ordered output
    (which it would fill in the wrong order) is refused, as a strided one is."""
    numcodecs = pytest.importorskip("numcodecs")
    from e2t import _core

    x = np.arange(2 * 30, dtype=np.float32)  # a chunk of 30 rows, 2 channels, channel-major
    chunk = numcodecs.Blosc(cname="lz4").encode(x)
    task = (chunk, 30, 5, 15, 1, 0)
    out = np.zeros((2, 2, 10), np.float32)
    _core.blosc_gather([task], out)
    np.testing.assert_array_equal(out[1], x.reshape(2, 30)[:, 5:15])
    for bad in (np.asfortranarray(np.zeros((2, 2, 10), np.float32)), np.zeros((2, 2, 20), np.float32)[:, :, ::2]):
        with pytest.raises(ValueError, match="out must be a C-contiguous float32 array"):
            _core.blosc_gather([task], bad)


def test_a_corrupt_chunk_names_the_array(blocks_store_dir, tmp_path):
    import shutil

    bad = tmp_path / "bad.zarr"
    shutil.copytree(blocks_store_dir, bad)
    ds = WindowDataset(bad, window=1000, fields=("emg",), decode="window")
    name = ds.sessions[int(ds.index_session[0])]
    shard = bad / "sessions" / name / "emg" / "c" / "0" / "0"
    raw = bytearray(shard.read_bytes())
    raw[1:16] = b"\xff" * 15  # the first chunk's Blosc header
    shard.write_bytes(bytes(raw))
    with pytest.raises(e2t.loader.LoaderError, match=r"emg"):
        ds[0]
    with pytest.raises(e2t.loader.LoaderError, match=r"emg"):
        WindowDataset(bad, window=1000, fields=("emg",), decode="chunk")[0]


def test_the_documented_training_loop_learns(store_dir):
    """docs/examples/train_emg_to_ctrl.py (shown in docs/loader.md) trains through a real
    DataLoader: its loss falls well below where it starts."""
    pytest.importorskip("torch")
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "docs" / "examples" / "train_emg_to_ctrl.py"
    spec = importlib.util.spec_from_file_location("train_emg_to_ctrl", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    split = open_store(store_dir).manifest["split"][0]
    losses = mod.main([str(store_dir), "--split", split, "--window", "500", "--epochs", "6", "--batch-size", "8", "--workers", "0", "--lr", "3e-3"])
    assert len(losses) >= 20 and all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3]), losses


def test_output_buffers_are_reused_only_when_released(fast_store_dir, synth_dir):
    """Batches are written into buffers handed out again once released: a window, a
    view of it or a batch still held is never overwritten by later reads."""
    ds = WindowDataset(fast_store_dir, window=1000, stride=700, fields=("emg", "joint_angles"))
    src = e2t.open_source(synth_dir)
    held = ds[0]
    view = ds.read_batch([1, 2])["joint_angles"][1]  # a view keeps its whole batch alive
    batch = ds.read_batch([3, 4])
    for _ in range(3):
        for i in range(5, len(ds), 3):
            ds.read_batch([i, i - 1])
            ds[i]
    for w, (i, f) in ((held, (0, "emg")), ({"x": view}, (2, "joint_angles")), ({"x": batch["emg"][0]}, (3, "emg"))):
        s = src.read(ds.sessions[int(ds.index_session[i])])
        t = int(ds.index_start[i])
        want = getattr(s, f)[t : t + 1000].T
        np.testing.assert_array_equal(w.get(f, w.get("x")), want)
    first = ds.read_batch([0, 1])["emg"]
    addr = first.__array_interface__["data"][0]
    del first
    assert ds.read_batch([2, 3])["emg"].__array_interface__["data"][0] == addr  # released: reused


def test_an_uncompressed_chunk_of_the_wrong_size_names_the_array(fast_store_dir, tmp_path):
    import shutil

    bad = tmp_path / "bad.zarr"
    shutil.copytree(fast_store_dir, bad)
    ds = WindowDataset(bad, window=1000, fields=("emg",))
    name = ds.sessions[int(ds.index_session[0])]
    shard = bad / "sessions" / name / "emg" / "c" / "0" / "0"
    import json

    meta = json.loads((bad / "sessions" / name / "emg" / "zarr.json").read_text())
    n = -(-meta["shape"][0] // meta["codecs"][0]["configuration"]["chunk_shape"][0])
    raw = bytearray(shard.read_bytes())
    at = len(raw) - 16 * n - 4  # the shard index: (offset, nbytes) per chunk, then a crc32c
    idx = np.frombuffer(raw[at : at + 16], dtype="<u8").copy()
    idx[1] -= 4  # the index says the first chunk is 4 bytes short
    raw[at : at + 16] = idx.tobytes()
    shard.write_bytes(bytes(raw))
    with pytest.raises(e2t.loader.LoaderError, match=r"emg.*shard 0: the shard index does not match its CRC32C"):
        ds[0]
    # unchecked, the loader still refuses a chunk of the wrong size
    with pytest.raises(e2t.loader.LoaderError, match=r"emg.*chunk 0: holds"):
        WindowDataset(bad, window=1000, fields=("emg",), verify_checksums=False)[0]


def test_window_info_can_be_left_out(fast_store_dir):
    fields = ("emg", "joint_angles", "no_ik_failure")
    full = WindowDataset(fast_store_dir, window=800, fields=fields)
    bare = WindowDataset(fast_store_dir, window=800, fields=fields, window_info=False)
    assert set(bare[0]) == set(fields) and {"session", "start", "window_start", "window_end"} <= set(full[0])
    idx = [0, len(full) - 1, 1]
    a, b = full.read_batch(idx), bare.read_batch(idx)
    for f in fields:
        np.testing.assert_array_equal(a[f], b[f])
    assert [set(w) for w in bare.__getitems__(idx)] == [set(fields)] * 3
