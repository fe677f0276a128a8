"""Training loaders: windows of a split of an e2t store, local or remote.

`WindowDataset` is a map-style dataset (``len``, ``[i]``) of fixed-length windows, as
emg2pose's loader gives, plus tendon controls. It is a valid
`torch.utils.data.Dataset` without importing torch, picklable for worker processes
(spawn or forkserver), and `batches()` yields ready batches for other frameworks.

Reading is built for random access: the window index comes from the manifest alone
(valid runs are stored there; the index is computed in Rust), and arrays are read
straight from the Zarr v3 shards by `e2t.store.shards` (the shard index, then one byte
range per chunk; `e2t.store.shard_reader` keeps the per-process cache, file maps and
opened sessions). Uncompressed arrays (``--layout fast``) are copied out of the
memory-mapped shards; Blosc chunks are decoded in Rust, whole into a bounded
per-process LRU cache or only the blocks a window needs. Output buffers are reused once
nothing refers to them.
Any fsspec URL works: a local path, ``file://``, ``http(s)://`` (a static server that
honours byte ranges; timeouts, retries and same-origin redirects from `e2t.store.remote`),
object storage.

Nothing is made up: every chunk read must be in the store (no fill values), the shard
indexes' and chunks' CRC32C are verified, the manifest is checked against the arrays and
the session markers (`write_id`), and any failure is a `LoaderError` naming session,
array and chunk.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence

import numpy as np
import polars as pl

from e2t.errors import LoaderError
from e2t.store.shard_reader import ShardReader
from e2t.store.shards import ShardArray, blosc_gather, decode_many

FIELDS = ("emg", "joint_angles", "ctrl", "act", "no_ik_failure", "tendon_valid")
"""Fields a window can carry. emg (C, T), joint_angles (20, T): the source; ctrl and act
(39, T): the tendon outputs brought onto the 2 kHz samples by the Rust resampler (or at
500 Hz, (39, n), with ``tendon_rate="model"``); no_ik_failure and tendon_valid (T,) masks."""

UP_ROWS = 16384
"""Source samples per cached stretch of ctrl/act brought to 2 kHz (chunk decoding)."""
MAX_SAMPLES = 1 << 36
"""Longest session the manifest may declare (397 days at 2 kHz)."""


def _runs_from_manifest(df: pl.DataFrame, col: str):
    """Per session, the valid runs' starts and lengths (source samples) from the
    manifest's list columns ``<col>_start`` and ``<col>_len``; None if the store
    predates them."""
    a, b = f"{col}_start", f"{col}_len"
    if a not in df.columns or b not in df.columns or df[a].null_count() or df[b].null_count():
        return None
    return df[a].to_list(), df[b].to_list()


def _window_indices(indices, n: int) -> list[int]:
    """`indices` as window numbers in [0, n) (negative ones count from the end), or an
    IndexError listing the ones out of range (the first 10, and how many)."""
    given = [int(i) for i in indices]
    bad = [i for i in given if not -n <= i < n]
    if bad:
        shown = ", ".join(map(str, bad[:10])) + (f", ... ({len(bad)} in all)" if len(bad) > 10 else "")
        raise IndexError(f"window{'s' if len(bad) > 1 else ''} {shown} out of range: the dataset has {n} windows (0..{n - 1}, or -{n}..-1)" if n else f"window{'s' if len(bad) > 1 else ''} {shown} out of range: the dataset has no windows")
    return [i + n if i < 0 else i for i in given]


class WindowDataset:
    """Fixed-length windows of the sessions of a split of an e2t store.

    `store`: a path or URL (or an open `e2t.store.Store`). Selection: `split`
    (train / val / test), `generalization` (user / stage / user_stage) and `where` (any
    Polars expression on the manifest). Windows: `window` samples at 2 kHz stepping by
    `stride` (default: the window), `jitter` (random first offset per run, changed with
    `set_epoch`), `padding=(left, right)` samples of context, `skip_invalid` (windows
    whose core touches an IK failure, or frames without tendon outputs when tendon
    fields are asked for, are skipped; with False windows tile the sessions and the
    masks say what is valid). `fields`: see `FIELDS`. `tendon_rate`: ``"source"`` (2 kHz,
    default) or ``"model"`` (500 Hz). `seed`: for jitter and `batches` shuffling.
    `cache_mb`: the per-process chunk cache. `decode`: ``"window"`` decodes only the
    compressed blocks a window touches (no cache of decoded data: for data larger than
    the cache), ``"chunk"`` decodes whole chunks into the cache, ``"auto"`` (default)
    picks ``"chunk"`` when the selection's decoded fields fit in `cache_mb`. `threads`:
    decode threads per process (the GIL is released; keep 1 with DataLoader workers).
    `max_tracking_error_deg`: frames whose controls do not reproduce the pose (the worst
    joint's achieved pose further than this from the conditioned reference, the store's
    ``tendon/tracking_error``) are False in ``tendon_valid``, so a loss masked by it skips
    them (needs the ``tendon_valid`` field and a store that has the array).
    `window_info`: every window carries ``session``, ``start``, ``window_start`` and
    ``window_end`` (default); False leaves only the fields, which torch's DataLoader
    workers then pass faster (each collated key is one more shared-memory tensor).
    `verify_checksums`: verify the shard indexes' and chunks' CRC32C (default; False
    only to measure what it costs). `timeout` ((connect, read) seconds, default (10,
    15)), `retries` (default 2) and `redirects` (``"same-origin"`` or ``"any"``): bounds
    of HTTP(S) reads (`e2t.store.remote`).

    Nothing is made up: a chunk that is missing, short, corrupt or unreadable, an
    array that disagrees with the manifest, or a session converted again since the
    manifest was read raises `LoaderError` naming session, array and chunk
    (docs/loader.md "What is guaranteed").
    """

    def __init__(
        self,
        store,
        split: str | None = None,
        generalization: str | None = None,
        where: pl.Expr | None = None,
        *,
        window: int = 2000,
        stride: int | None = None,
        jitter: bool = False,
        padding: tuple[int, int] = (0, 0),
        skip_invalid: bool = True,
        fields: Sequence[str] = ("emg", "joint_angles", "no_ik_failure"),
        tendon_rate: str = "source",
        seed: int = 0,
        epoch: int = 0,
        cache_mb: float = 256,
        decode: str = "auto",
        threads: int = 1,
        storage_options: dict | None = None,
        max_tracking_error_deg: float | None = None,
        window_info: bool = True,
        verify_checksums: bool = True,
        timeout: tuple[float, float] | float | None = None,
        retries: int | None = None,
        redirects: str = "same-origin",
    ):
        from e2t.store.remote import http_options
        from e2t.store import Store, open_store

        unknown = [f for f in fields if f not in FIELDS]
        if unknown:
            raise ValueError(f"unknown field(s) {unknown}; fields are {FIELDS}")
        if tendon_rate not in ("source", "model"):
            raise ValueError(f"tendon_rate must be 'source' or 'model', got {tendon_rate!r}")
        if decode not in ("auto", "window", "chunk"):
            raise ValueError(f"decode must be 'auto', 'window' or 'chunk', got {decode!r}")
        if int(threads) < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if window < 1 or (stride is not None and stride < 1) or min(padding) < 0:
            raise ValueError("window and stride must be >= 1 and padding >= 0")
        if isinstance(store, Store):
            st = store
            storage_options = http_options(st.url, st.loc.storage_options if storage_options is None else storage_options, timeout=timeout, retries=retries, redirects=redirects)
        else:
            storage_options = http_options(str(store), storage_options, timeout=timeout, retries=retries, redirects=redirects)
            st = open_store(store, storage_options=storage_options)
        self.url = st.url
        self.storage_options = storage_options
        self.verify_checksums = bool(verify_checksums)
        self.window, self.stride = int(window), int(stride or window)
        self.jitter, self.padding, self.skip_invalid = bool(jitter), (int(padding[0]), int(padding[1])), bool(skip_invalid)
        self.fields = tuple(fields)
        self.tendon_rate = tendon_rate
        self.seed, self.epoch = int(seed), int(epoch)
        self.cache_mb = cache_mb
        self.decode, self.threads = decode, int(threads)
        self.window_info = bool(window_info)
        rows = st.select(split, generalization, where=where)
        self.max_tracking_error_deg = None if max_tracking_error_deg is None else float(max_tracking_error_deg)
        if self.max_tracking_error_deg is not None:
            if not self.max_tracking_error_deg >= 0:
                raise ValueError(f"max_tracking_error_deg must be >= 0, got {max_tracking_error_deg!r}")
            if "tendon_valid" not in self.fields:
                raise ValueError("max_tracking_error_deg masks the tendon_valid field: ask for it in fields=")
            lacking = [r["filename"] for r in rows.select("filename", "arrays").iter_rows(named=True) if "tendon/tracking_error" not in (r["arrays"] or "")]
            if lacking:
                raise ValueError(
                    f"{st.url}: {len(lacking)} session(s) have no per-frame tracking error (e.g. {lacking[0]}): "
                    "the store was made by an older e2t; convert again to a new store to mask by it"
                )
        rows = self._checked_rows(st, rows)
        self.sessions = rows["filename"].to_list()
        self.write_ids = rows["write_id"].to_list() if "write_id" in rows.columns else [None] * rows.height
        self.lengths = rows["samples"].cast(pl.Int64).to_numpy() if rows.height else np.zeros(0, np.int64)
        self.frames = rows["frames"].cast(pl.Int64).to_numpy() if rows.height else np.zeros(0, np.int64)
        self.factor = 4
        self._runs = self._valid_runs(st, rows)
        self._build_index()
        self._reader = self._row = None
        # decoded bytes of the fields read, over the selection: "auto" caches whole
        # chunks only when all of them fit the cache
        per_sample = {"emg": 64, "joint_angles": 80, "no_ik_failure": 1}
        up = 5 if tendon_rate == "source" else 1  # the frames, and 4 samples a frame at 2 kHz
        per_frame = {"ctrl": 156 * up, "act": 156 * up, "tendon_valid": 1}
        self.decoded_bytes = int(self.lengths.sum()) * sum(per_sample.get(f, 0) for f in self.fields) + int(self.frames.sum()) * sum(per_frame.get(f, 0) for f in self.fields)
        self.whole_chunks = decode == "chunk" or (decode == "auto" and self.decoded_bytes <= self.cache_mb * 2**20)

    # -- the manifest, checked ---------------------------------------------------

    def _checked_rows(self, st, rows: pl.DataFrame) -> pl.DataFrame:
        """The manifest rows to read: names usable as in `Store.session`, lengths
        bounded, and only sessions whose group is complete and is the one the manifest
        describes (`e2t.store.check_lengths` and `check_marker`; others left out with a
        warning)."""
        from e2t.store import SPLIT_FIELDS, check_lengths, check_marker, check_name, read_markers
        from e2t.errors import MarkerDisagrees, StoreError

        for col in ("filename", "samples", "frames"):
            if col not in rows.columns:
                raise LoaderError(f"{self.url}: the manifest has no {col!r} column")
        for name, n, nf in rows.select("filename", "samples", "frames").iter_rows():
            try:
                check_name(name)
            except StoreError as e:
                raise LoaderError(f"{self.url}: manifest row {name!r}: {e}") from None
            for what, v in (("samples", n), ("frames", nf)):
                if not isinstance(v, int) or not 0 <= v <= MAX_SAMPLES:
                    raise LoaderError(f"{self.url}: session {name!r}: the manifest says {v!r} {what}, not a session length (0 .. 2**36)")
        if not rows.height:
            return rows
        names = rows["filename"].to_list()
        markers = read_markers(st.loc, names, keep=("write_id", "params_hash", "source", "samples", "frames", "row"))
        cols = [c for c in ("filename", "samples", "frames", "write_id", "params_hash", "source_sha256", *SPLIT_FIELDS) if c in rows.columns]
        keep, left = [], []
        for row in rows.select(cols).iter_rows(named=True):  # the checks of Store.session and Store.complete
            name, m = row["filename"], markers.get(row["filename"])
            if m is None:
                left.append(f"{name} (its group is missing or incomplete)")
                continue
            try:
                check_lengths(row, m)
                check_marker(self.url, name, row, m)
            except MarkerDisagrees as e:
                left.append(f"{name} ({e.reason})")
                continue
            keep.append(name)
        if left:
            warnings.warn(f"{self.url}: {len(left)} session(s) left out: {'; '.join(left[:5])}{' ...' if len(left) > 5 else ''}", stacklevel=3)
            rows = rows.filter(pl.col("filename").is_in(keep))
        return rows

    # -- the index ---------------------------------------------------------------

    @property
    def runs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The valid runs the window index is built from (2 kHz samples; tendon runs
        when a tendon field is read, else IK runs): per run, its session (an index into
        `sessions`), first sample and length."""
        return self._runs

    @property
    def _needs_tendon(self) -> bool:
        return any(f in ("ctrl", "act", "tendon_valid") for f in self.fields)

    def _valid_runs(self, st, rows: pl.DataFrame):
        """Valid runs (2 kHz samples) per session: from the manifest's run columns, or
        (older stores) from each session's masks."""
        col = "tendon_runs" if self._needs_tendon else "ik_runs"
        got = _runs_from_manifest(rows, col)
        if got is not None:
            starts, lens = got
        else:
            import e2t._core as _core

            starts, lens = [], []
            for name in self.sessions:
                s = st.session(name)
                if self._needs_tendon:
                    v = np.repeat(np.asarray(s.tendon.valid[:]), self.factor)[: s.samples]
                else:
                    v = np.asarray(s.ik_valid[:])
                a, b = _core.runs_of(np.ascontiguousarray(v, dtype=bool))
                starts.append(a.tolist())
                lens.append(b.tolist())
        rs = np.array([i for i, a in enumerate(starts) for _ in a], dtype=np.int64)
        ra = np.array([x for a in starts for x in a], dtype=np.int64)
        rl = np.array([x for a in lens for x in a], dtype=np.int64)
        return rs, ra, rl

    def _build_index(self) -> None:
        import e2t._core as _core

        rs, ra, rl = self._runs
        try:
            self.index_session, self.index_start = _core.window_index(
                np.ascontiguousarray(self.lengths, dtype=np.int64), rs, ra, rl, self.window, self.stride,
                pad_left=self.padding[0], pad_right=self.padding[1], jitter=self.jitter,
                require_valid=self.skip_invalid, seed=self.seed, epoch=self.epoch,
            )  # fmt: skip
        except ValueError as e:
            raise LoaderError(f"{self.url}: the manifest's lengths and valid runs give no window index: {e}") from None

    def set_epoch(self, epoch: int) -> None:
        """New jitter offsets (deterministic for the seed and epoch)."""
        self.epoch = int(epoch)
        if self.jitter:
            self._build_index()

    def __len__(self) -> int:
        return len(self.index_start)

    # -- reading -----------------------------------------------------------------

    def __getstate__(self):
        d = self.__dict__.copy()
        d["_reader"] = d["_row"] = None  # file handles and caches are per process
        return d

    def _open(self) -> ShardReader:
        r = self._reader
        if r is None:
            r = ShardReader(self.url, self.storage_options, int(self.cache_mb * 2**20), verify_checksums=self.verify_checksums)
            self._reader = r
            self._row = {n: k for k, n in enumerate(self.sessions)}
        return r

    @property
    def reader(self) -> ShardReader:
        """This process's `e2t.store.shard_reader.ShardReader` of the store (made on first
        use; each DataLoader worker makes its own): its chunk cache, file maps and the
        sessions opened."""
        return self._open()

    def _arrays_of(self) -> list[str]:
        names = {"emg": ["emg"], "joint_angles": ["joint_angles"], "no_ik_failure": ["ik_valid"], "ctrl": ["tendon/ctrl"], "act": ["tendon/act"], "tendon_valid": ["tendon/valid"]}
        out = [a for f in self.fields for a in names[f]]
        if self.max_tracking_error_deg is not None:
            out.append("tendon/tracking_error")
        return out

    def _session(self, session: str) -> dict:
        """The arrays of a session of the selection, opened and checked
        (`ShardReader.open_session`: against its marker, the manifest's lengths and write
        id, and the reader's bounds)."""
        r = self._open()
        got = r.sessions.get(session)
        if got is not None:
            return got
        k = self._row.get(session)
        if k is None:
            raise LoaderError(f"{self.url}: session {session!r} is not in this dataset's selection")
        return r.open_session(session, self._arrays_of(), samples=int(self.lengths[k]), frames=int(self.frames[k]), write_id=self.write_ids[k])

    def array(self, session: str, name: str) -> ShardArray:
        """Array `name` (``emg``, ``tendon/ctrl``, ...) of `session`, as this process reads
        it (opened and checked on first use); LoaderError if the session is not in the
        selection or the array is not among those the fields read."""
        a = self._session(session).get(name)
        if a is None:
            raise LoaderError(f"{self.url}: session {session!r}: array {name!r} was not opened (not among the fields)")
        return a


    def __getitem__(self, i: int) -> dict:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"window {i} out of range ({len(self)} windows)")
        b = self._read([i])
        return {k: (v[0] if isinstance(v, (list, np.ndarray)) else v) for k, v in b.items()}

    def __getitems__(self, indices: Sequence[int]) -> list[dict]:
        """Many windows in one read (torch's DataLoader calls this for a batch)."""
        idx = _window_indices(indices, len(self))
        b = self._read(idx)
        return [{k: v[j] for k, v in b.items()} for j in range(len(idx))]

    def read_batch(self, indices: Sequence[int]) -> dict:
        """Windows `indices` as one batch: arrays stacked on a first axis, and lists of
        session names and offsets (what `collate` of the single windows gives)."""
        return self._read(_window_indices(indices, len(self)))

    def _read(self, idx: list[int], whole: bool | None = None) -> dict:
        r = self._open()
        out = self._read_fields(idx, whole)
        r.after_read()
        return out

    def _read_fields(self, idx: list[int], whole: bool | None = None) -> dict:
        whole = self.whole_chunks if whole is None else whole
        sess = [int(self.index_session[i]) for i in idx]
        starts = [int(self.index_start[i]) for i in idx]
        names = [self.sessions[k] for k in sess]
        length = self.window + self.padding[0] + self.padding[1]
        i0s = [t - self.padding[0] for t in starts]
        out: dict = {"session": names, "start": starts, "window_start": i0s, "window_end": [a + length for a in i0s]} if self.window_info else {}
        nw = len(idx)
        for f in self.fields:
            if f in ("emg", "joint_angles"):
                arrs = [self.array(nm, f) for nm in names]
                cols = arrs[0].shape[1] if arrs else (16 if f == "emg" else 20)
                buf = self._reader.outputs.get((nw, cols, length))
                for w, (a, i0) in enumerate(zip(arrs, i0s)):
                    if a.shape[1] != cols:
                        raise LoaderError(f"{self.url}: {names[w]}/{f} has {a.shape[1]} columns, others {cols}")
                    if i0 < 0 or i0 + length > a.shape[0]:
                        buf[w] = 0.0  # outside the session (padding at its edges)
                self._fill(arrs, i0s, length, buf, whole, f, names)
                out[f] = buf
            elif f == "no_ik_failure":
                v = np.zeros((nw, length), dtype=bool)
                for w, (nm, i0) in enumerate(zip(names, i0s)):
                    a = self.array(nm, "ik_valid")
                    r0, r1 = max(0, i0), min(a.shape[0], i0 + length)
                    if r1 > r0:
                        v[w, r0 - i0 : r1 - i0] = a.read(r0, r1)
                out[f] = v
            elif f in ("ctrl", "act"):
                out[f] = self._tendon(names, f, i0s, length, whole)
            elif f == "tendon_valid":
                v = np.zeros((nw, length), dtype=bool)
                for w, (nm, i0) in enumerate(zip(names, i0s)):
                    a = self.array(nm, "tendon/valid")
                    k0 = max(0, i0) // self.factor
                    k1 = -(-(i0 + length) // self.factor) + 1
                    fr = a.read(k0, k1)
                    if self.max_tracking_error_deg is not None and len(fr):
                        te = self.array(nm, "tendon/tracking_error").read(k0, k1)
                        fr = fr & (te <= self.max_tracking_error_deg)  # NaN (no output) is not <=
                    if len(fr):
                        j = np.arange(i0, i0 + length) // self.factor - k0
                        inside = (j >= 0) & (j < len(fr)) & (np.arange(i0, i0 + length) >= 0)
                        v[w, inside] = fr[j[inside]]
                out[f] = v
        return out

    def _fill(self, arrs: list[ShardArray], starts: list[int], n: int, buf: np.ndarray, whole: bool, label: str, names: list[str]) -> None:
        """Rows ``start .. start + n`` of window w's array into ``buf[w]`` (rows outside
        the array are left as they are): the batch's whole chunks decoded first (on the
        dataset's threads), then copies out of decoded chunks, or block decoding."""
        spans = [(max(0, s0), min(a.shape[0], s0 + n)) for a, s0 in zip(arrs, starts)]
        need: dict = {}
        for a, (r0, r1) in zip(arrs, spans):
            if r1 > r0:
                a.missing(r0, r1, need, whole)
        decode_many(need, self.threads)
        tasks: list = []
        for w, (a, s0, (r0, r1)) in enumerate(zip(arrs, starts, spans)):
            if r1 > r0:
                a.plan(r0, r1, buf, w, r0 - s0, tasks, whole)
        blosc_gather(tasks, buf, self.threads)

    def _tendon(self, names: list[str], name: str, i0s: list[int], length: int, whole: bool) -> np.ndarray:
        """ctrl or act of each window: the stored 500 Hz frames brought onto the 2 kHz
        samples by the Rust resampler (per cached stretch of a session when decoding
        whole chunks, else per window), or the frames the window covers
        (``tendon_rate="model"``)."""
        import e2t._core as _core

        f = self.factor
        arrs = [self.array(nm, f"tendon/{name}") for nm in names]
        cols = arrs[0].shape[1] if arrs else 39
        nw = len(names)
        if self.tendon_rate == "source" and whole:
            res = self._reader.outputs.get((nw, cols, length))
            for w, (a, i0) in enumerate(zip(arrs, i0s)):
                for c in range(i0 // UP_ROWS, (i0 + length - 1) // UP_ROWS + 1):
                    x = self._upsampled(a, c)
                    lo, hi = max(i0, c * UP_ROWS), min(i0 + length, (c + 1) * UP_ROWS)
                    res[w, :, lo - i0 : hi - i0] = x[:, lo - c * UP_ROWS : hi - c * UP_ROWS]
            return res
        if self.tendon_rate == "model":
            k0s = [-(-i0 // f) for i0 in i0s]
            n_each = [-(-(i0 + length) // f) - k0 for i0, k0 in zip(i0s, k0s)]
            nf = max(n_each, default=-(-length // f))
        else:
            margin = 32  # frames: more than half the upsampling filter (207 taps at 2 kHz)
            k0s = [i0 // f - margin for i0 in i0s]
            nf = (length + f - 1) // f + 2 + 2 * margin
        buf = np.full((nw, cols, nf), np.nan, dtype=np.float32)
        self._fill(arrs, k0s, nf, buf, whole, f"tendon/{name}", names)
        if self.tendon_rate == "model":
            if nw and len(set(n_each)) > 1:  # windows covering one frame fewer: NaN-padded at the end
                for w, n in enumerate(n_each):
                    buf[w, :, n:] = np.nan
            return buf
        res = self._reader.outputs.get((nw, cols, length))
        for w, (i0, k0) in enumerate(zip(i0s, k0s)):
            # NaN frames (outside valid runs) held from the nearest valid frame
            y = _fill_nan(buf[w].T.astype(np.float64))
            up = _core.resample(y, f, 1)  # sample j is at source sample k0*f + j
            a = i0 - k0 * f
            res[w] = np.clip(up[a : a + length], 0.0, 1.0).T
        return res

    def _upsampled(self, a: ShardArray, c: int) -> np.ndarray:
        """Chunk `c` (source samples c*UP_ROWS ..) of a tendon array brought to 2 kHz,
        (muscles, UP_ROWS) float32, cached: the chunk-decoding path resamples each
        stretch of a session once, not once per window."""
        import e2t._core as _core

        key = (a.path, "2kHz", c)
        x = a.cache.get(key)
        if x is not None:
            return x
        f, m = self.factor, 32  # frames of margin: more than half the filter (207 taps at 2 kHz)
        k0, k1 = c * UP_ROWS // f - m, (c + 1) * UP_ROWS // f + m
        r0, r1 = max(0, k0), min(a.shape[0], k1)
        y = np.full((k1 - k0, a.shape[1]), np.nan)
        if r1 > r0:
            y[r0 - k0 : r1 - k0] = a.read(r0, r1, keep=False).T  # the 2 kHz stretch is what is kept
        up = _core.resample(_fill_nan(y), f, 1)  # sample j is at source sample k0*f + j
        x = np.ascontiguousarray(np.clip(up[m * f : m * f + UP_ROWS], 0.0, 1.0).T, dtype=np.float32)
        a.cache.put(key, x)
        return x

    def batches(
        self,
        batch_size: int,
        *,
        shuffle: bool = True,
        drop_last: bool = False,
        seed: int | None = None,
        pool_chunks: int = 0,
    ) -> Iterator[dict]:
        """Ready batches (dicts of stacked arrays, plus lists of names and starts) over
        one pass of the windows; shuffled with `seed` (default: the dataset's seed plus
        its epoch).

        `pool_chunks > 0` shuffles locally, for speed on compressed data: windows are
        grouped by the stored chunk they start in, the groups are visited in random
        order, and the windows of `pool_chunks` groups at a time are shuffled together
        (a shuffle buffer), so each chunk is decoded whole about once per pass and
        every window is cut from decoded chunks. Keep the cache (`cache_mb`) larger than
        `pool_chunks` + 1 chunks of every field read (in the default layout: 16,384
        samples = 1 MiB of EMG, 65,536 samples = 5 MiB of joint angles, 32,768 frames =
        5 MiB of ctrl or act; the `fast` layout's EMG and joint angles are not cached)."""
        rng = np.random.default_rng(self.seed + self.epoch if seed is None else seed)
        order = self._local_order(rng, pool_chunks) if (shuffle and pool_chunks > 0) else np.arange(len(self))
        if shuffle and pool_chunks <= 0:
            rng.shuffle(order)
        whole = True if pool_chunks > 0 else None
        for b in range(0, len(order), batch_size):
            idx = order[b : b + batch_size]
            if drop_last and len(idx) < batch_size:
                return
            yield self._read([int(i) for i in idx], whole=whole)

    def _local_order(self, rng: np.random.Generator, pool_chunks: int) -> np.ndarray:
        if len(self) == 0:
            return np.zeros(0, dtype=np.int64)
        rows = self.array(self.sessions[int(self.index_session[0])], "emg").rows if "emg" in self.fields else 16384
        key = self.index_session.astype(np.int64) * (1 << 32) + self.index_start // rows
        groups = np.unique(key, return_inverse=True)[1]
        perm = rng.permutation(groups.max() + 1)  # a random visiting order of the groups
        rank = perm[groups]
        order = np.lexsort((rng.random(len(self)), rank))  # by group rank, random within
        ranks = rank[order]  # sorted: each pool of groups is one slice
        bounds = np.searchsorted(ranks, np.arange(0, int(ranks.max()) + 1 + pool_chunks, pool_chunks))
        for a, b in zip(bounds[:-1], bounds[1:]):
            rng.shuffle(order[a:b])
        return order

    def cache_stats(self) -> dict:
        """This process's decoded-chunk cache: hits, misses and the bytes it holds."""
        c = self._open().cache
        return {"hits": c.hits, "misses": c.misses, "bytes": c.bytes}


def collate(items: list[dict]) -> dict:
    """Stack a list of windows into a batch (arrays stacked on a new first axis)."""
    out: dict = {}
    for k in items[0]:
        v = [it[k] for it in items]
        out[k] = np.stack(v) if isinstance(v[0], np.ndarray) else v
    return out


def _fill_nan(y: np.ndarray) -> np.ndarray:
    """Each NaN row (outside valid runs) replaced by the nearest valid row, before
    filtering: a valid run is then extended by holding its own edge values (when the
    gap to the next run is at least twice the filter's half length), so its filtered
    values do not depend on where the stretch being filtered begins."""
    bad = np.isnan(y).any(axis=1)
    if not bad.any():
        return y
    if bad.all():
        return np.zeros_like(y)
    n = len(y)
    pos = np.arange(n)
    left = np.where(~bad, pos, -1)
    np.maximum.accumulate(left, out=left)
    right = np.where(~bad, pos, n)
    right = np.minimum.accumulate(right[::-1])[::-1]
    use_right = (left < 0) | ((right < n) & (right - pos < pos - left))
    return y[np.where(use_right, right, left)]


__all__ = ["FIELDS", "LoaderError", "WindowDataset", "collate"]
