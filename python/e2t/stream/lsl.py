"""Transports for the streaming decoder: Lab Streaming Layer in and out, a stored
session replayed as the source, and the stream log.

- `LslSource(name)`: an LSL inlet on a 16-channel (the model's input channels) 2 kHz
  stream, found by name; chunks come with their LSL timestamps.
- `ReplaySource(store, session, speed)`: a stored session's sEMG in chunks, paced at
  `speed` times real time (0: as fast as it goes), stamped `t0 + i / 2000`; a consumer
  that falls behind gets the chunks due at once (`paced_chunks`).
- `replay_to_lsl(store, session, name, speed)`: the same published as an LSL stream (a
  wristband without hardware).
- `LslSink(name, channels, rate)`: an LSL outlet for the outputs, each sample pushed
  with the timestamp of the input sample it stands for.
- `run_stream(decoder, source, sink)`: the loop; returns a `StreamLog` (per chunk: the
  samples in, the outputs out, the compute time, and the age of the newest output when
  it was published), written as CSV that `e2t plot --stream-log` draws.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import numpy as np

from e2t.errors import StreamError
from e2t.stream.decoder import SAMPLE_HZ, Decoder, Output
from e2t.stream.log import read_log  # noqa: F401  (re-exported)


def pylsl():
    """pylsl, or a StreamError saying why not (not installed, or liblsl not loadable)."""
    try:
        import pylsl as lsl

        lsl.local_clock()
    except (ImportError, RuntimeError, OSError) as e:
        raise StreamError(f"LSL needs pylsl with its liblsl (pip install 'e2t[stream]'): {e}") from None
    return lsl


def clock() -> float:
    """LSL's clock (seconds), or time.monotonic without pylsl."""
    try:
        return pylsl().local_clock()
    except StreamError:
        return time.monotonic()


# ---------------------------------------------------------------------------
# sources: iterables of (chunk (n, channels) float32, times (n,))


class ReplaySource:
    """A stored session's sEMG (or, for tendon2pose models, its 2 kHz controls are not
    stored: sEMG only) in chunks of `chunk` samples, paced at `speed` x real time (0 or
    None: unpaced), stamped `t0 + i / 2000` with t0 the clock at the start."""

    def __init__(self, store, session: str, *, speed: float | None = 1.0, chunk: int = 40, start: float = 0.0, seconds: float | None = None):
        from e2t.store.session_window import resolve_session
        from e2t.store import open_store

        self.store = open_store(store) if isinstance(store, (str, Path)) else store
        self.name = resolve_session(self.store, session)
        self.session = self.store.session(self.name)
        f = int(self.session.tendon.factor)
        self.i0 = self.session.index(start) // f * f  # on a 500 Hz frame, so outputs fall on the store's frames
        self.i1 = self.session.samples if seconds is None else max(self.i0, self.session.index(start + seconds))
        if self.i1 <= self.i0:
            raise StreamError(f"session {self.name!r}: no samples in [{start}, {start + (seconds or 0)}) s")
        self.emg = np.asarray(self.session.emg[self.i0 : self.i1], dtype=np.float32)
        self.speed, self.chunk = (float(speed) if speed else 0.0), int(chunk)
        if self.chunk < 1:
            raise StreamError(f"--chunk must be >= 1 sample, got {chunk}")
        self.t0: float | None = None

    def __iter__(self):
        self.t0 = clock()
        yield from paced_chunks(self.emg, self.t0, self.speed, self.chunk)


def paced_chunks(x: np.ndarray, t0: float, speed: float, chunk: int):
    """x (n, channels) in chunks of `chunk` samples stamped t0 + i / 2000, paced at
    `speed` x real time (0: unpaced): a chunk is due when its last sample has been
    recorded, and a consumer that has fallen behind gets every whole chunk due by then
    at once (as an LSL inlet's pull_chunk gives every sample that has arrived)."""
    wall0 = time.perf_counter()
    n, i = len(x), 0
    while i < n:
        j = min(n, i + chunk)
        if speed > 0:
            wait = wall0 + j / SAMPLE_HZ / speed - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            else:  # behind: the chunks due by now
                due = int((time.perf_counter() - wall0) * speed * SAMPLE_HZ)
                j = min(n, max(j, i + (due - i) // chunk * chunk))
        yield x[i:j], t0 + np.arange(i, j) / SAMPLE_HZ
        i = j


class LslSource:
    """An LSL inlet on the stream named `name`: it must have the model's channel count
    and a nominal rate of 2,000 Hz. Iterating yields its chunks with their timestamps
    (LSL's, clock offsets applied) until `seconds` of samples or `idle` seconds with
    none."""

    def __init__(self, name: str, channels: int, *, timeout: float = 10.0, idle: float = 2.0, seconds: float | None = None):
        lsl = pylsl()
        found = lsl.resolve_byprop("name", name, 1, timeout)
        if not found:
            raise StreamError(f"no LSL stream named {name!r} found in {timeout:g} s")
        info = found[0]
        if info.channel_count() != channels:
            raise StreamError(f"LSL stream {name!r} has {info.channel_count()} channels; the model takes {channels}")
        if abs(info.nominal_srate() - SAMPLE_HZ) > 1e-6:
            raise StreamError(f"LSL stream {name!r} is at {info.nominal_srate():g} Hz; the model takes 2000 Hz sEMG")
        self.inlet = lsl.StreamInlet(info, max_buflen=60, processing_flags=lsl.proc_clocksync)
        self.inlet.open_stream(timeout)
        self.channels, self.idle, self.seconds = channels, float(idle), seconds
        self.buf = np.zeros((4096, channels), np.float32)

    def __iter__(self):
        got, last = 0, time.monotonic()
        limit = None if self.seconds is None else int(round(self.seconds * SAMPLE_HZ))
        while limit is None or got < limit:
            _, ts = self.inlet.pull_chunk(timeout=0.05, max_samples=len(self.buf), dest_obj=self.buf)
            if not ts:
                if time.monotonic() - last > self.idle:
                    return
                continue
            last = time.monotonic()
            n = len(ts) if limit is None else min(len(ts), limit - got)
            got += n
            yield self.buf[:n].copy(), np.asarray(ts[:n], dtype=np.float64)


def replay_to_lsl(store, session: str, name: str, *, speed: float = 1.0, chunk: int = 40, start: float = 0.0, seconds: float | None = None, wait: float = 10.0) -> threading.Thread:
    """Publish a stored session's sEMG as an LSL stream `name` (16 channels, 2 kHz,
    type EMG) from a thread, each sample stamped t0 + i / 2000; it waits up to `wait`
    seconds for a consumer first. Returns the started thread (`.outlet`, `.source`)."""
    lsl = pylsl()
    src = ReplaySource(store, session, speed=speed, chunk=chunk, start=start, seconds=seconds)
    info = lsl.StreamInfo(name, "EMG", src.emg.shape[1], SAMPLE_HZ, "float32", f"e2t-replay-{src.name}")
    outlet = lsl.StreamOutlet(info, chunk_size=chunk, max_buffered=60)

    def run():
        outlet.wait_for_consumers(wait)
        for x, t in src:
            outlet.push_chunk(x, t.tolist())

    th = threading.Thread(target=run, name=f"lsl-replay-{name}", daemon=True)
    th.outlet, th.source = outlet, src  # type: ignore[attr-defined]
    th.start()
    return th


class LslSink:
    """An LSL outlet `name` of `channels` float32 channels at `rate` Hz (type Control
    for muscle controls, Pose for joint angles); `push` sends an `Output` with each
    sample's own timestamp."""

    def __init__(self, name: str, channels: int, rate: float, kind: str = "Control", labels=None):
        lsl = pylsl()
        info = lsl.StreamInfo(name, kind, channels, rate, "float32", f"e2t-stream-{name}")
        if labels:
            chans = info.desc().append_child("channels")
            for lab in labels:
                chans.append_child("channel").append_child_value("label", str(lab))
        self.outlet = lsl.StreamOutlet(info, chunk_size=0, max_buffered=60)

    def push(self, out: Output) -> None:
        """Send the outputs, each sample with its own timestamp."""
        if len(out):
            self.outlet.push_chunk(np.ascontiguousarray(out.values, dtype=np.float32), out.times.tolist())


# ---------------------------------------------------------------------------
# the loop and its log


@dataclasses.dataclass
class StreamLog:
    """Per chunk: `received` (clock at receipt), `samples`, `outputs`, `compute_ms` (the
    decoder's push), `age_ms` (clock at publication minus the newest output's
    timestamp; NaN for chunks without outputs). `outputs_all` holds every output."""

    received: list = dataclasses.field(default_factory=list)
    samples: list = dataclasses.field(default_factory=list)
    outputs: list = dataclasses.field(default_factory=list)
    compute_ms: list = dataclasses.field(default_factory=list)
    age_ms: list = dataclasses.field(default_factory=list)
    index: list = dataclasses.field(default_factory=list)
    times: list = dataclasses.field(default_factory=list)
    values: list = dataclasses.field(default_factory=list)
    wall_s: float = 0.0
    hop_ms: float = float("nan")
    lookahead_ms: float = float("nan")

    def output(self) -> Output:
        """Every output of the stream, concatenated."""
        if not self.index:
            return Output(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 0), np.float32))
        return Output(np.concatenate(self.index), np.concatenate(self.times), np.concatenate(self.values))

    def frame(self):
        """The per-chunk log as a Polars DataFrame."""
        import polars as pl

        return pl.DataFrame({
            "received": np.asarray(self.received, np.float64), "samples": np.asarray(self.samples, np.int64),
            "outputs": np.asarray(self.outputs, np.int64), "compute_ms": np.asarray(self.compute_ms, np.float64),
            "age_ms": np.asarray(self.age_ms, np.float64),
        })  # fmt: skip

    def write(self, path) -> Path:
        """Write the per-chunk log as CSV (what `e2t plot LOG --stream-log` draws)."""
        path = Path(path)
        self.frame().write_csv(path)
        return path

    def summary(self) -> str:
        """One line: samples, outputs, real-time factor, compute per chunk and output age."""
        c = np.asarray(self.compute_ms, np.float64)
        a = np.asarray(self.age_ms, np.float64)
        a = a[np.isfinite(a)]
        n = int(np.sum(self.samples))
        rt = n / SAMPLE_HZ / self.wall_s if self.wall_s > 0 else float("nan")
        out = f"{n} samples in {len(c)} chunks, {int(np.sum(self.outputs))} outputs in {self.wall_s:.2f} s ({rt:.1f}x real time)"
        if len(c):
            out += f"; compute per chunk median {np.median(c):.3f} ms, p99 {np.percentile(c, 99):.3f} ms"
        if len(a):
            out += f"; age of the newest output at publication median {np.median(a):.1f} ms, p99 {np.percentile(a, 99):.1f} ms"
        out += f"; the decoder's look-ahead {self.lookahead_ms:.1f} ms"
        return out


def run_stream(decoder: Decoder, source, sink: LslSink | None = None, *, keep: bool = True, progress: bool = False, view=None) -> StreamLog:
    """Push every chunk of `source` through `decoder`, publish to `sink` (and hand each
    chunk with its outputs to `view`, an `e2t.pictures.view.LiveView`); the log."""
    import torch
    from tqdm import tqdm

    log = StreamLog(lookahead_ms=decoder.lookahead / SAMPLE_HZ * 1e3)
    total = getattr(source, "emg", None)
    bar = tqdm(total=None if total is None else len(total), unit="sample", unit_scale=True, desc="stream", disable=not progress, dynamic_ncols=True)
    t_start = time.perf_counter()
    with torch.inference_mode():
        for x, t in source:
            rec = clock()
            c0 = time.perf_counter()
            out = decoder.push(x, t)
            c1 = time.perf_counter()
            if sink is not None:
                sink.push(out)
            pub = clock()
            if view is not None:
                view.push(x, out)
            log.received.append(rec)
            log.samples.append(len(x))
            log.outputs.append(len(out))
            log.compute_ms.append((c1 - c0) * 1e3)
            log.age_ms.append((pub - out.times[-1]) * 1e3 if len(out) else float("nan"))
            if keep and len(out):
                log.index.append(out.index)
                log.times.append(out.times)
                log.values.append(out.values)
            bar.update(len(x))
    bar.close()
    log.wall_s = time.perf_counter() - t_start
    if log.samples:  # the source's chunk (a paced replay that fell behind hands over several at once)
        log.hop_ms = float(getattr(source, "chunk", None) or np.median(log.samples)) / SAMPLE_HZ * 1e3
    return log


__all__ = ["LslSink", "LslSource", "ReplaySource", "StreamLog", "clock", "paced_chunks", "pylsl", "read_log", "replay_to_lsl", "run_stream"]
