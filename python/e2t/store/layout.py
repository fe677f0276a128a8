"""How each array is laid out: chunks, shards, codecs, fill values, array attributes,
and how time is stored (docs/store.md has the measurements behind every choice)."""

from __future__ import annotations

import numpy as np

from e2t.dataformat import JOINT_NAMES, SAMPLE_RATE
from e2t.store.common import EMG_NAMES

CHUNK_SAMPLES = 16384  # rows per chunk of the 2 kHz 2-D arrays: 1 MiB of EMG, 1.25 MiB of joint angles
CHUNK_FRAMES = 8192  # rows per chunk of the 500 Hz 2-D arrays: 1.25 MiB of ctrl or act
BLOSC_LEVEL = 3  # zstd level inside Blosc: 5 compresses 0.4-2% better at half the speed (docs/store.md)
BLOSC_BLOCK = 1 << 20  # blosc block size: one block per ~1 MiB chunk compresses better than blosc's default
LONG = 4
"""``compact``: LONG_ARRAYS in chunks and Blosc blocks LONG times as long (65,536 samples,
32,768 frames: ~5 MiB): zstd's longer context takes 4-12% off them (docs/store.md)."""
LONG_ARRAYS = ("joint_angles", "tendon/ctrl", "tendon/act", "tendon/joint_angles")
LAYOUTS = ("compact", "fast")
"""Array layouts: ``compact`` (Blosc-zstd in 1 MiB blocks: the smallest store) and
``fast`` (EMG and joint angles uncompressed, channel-major: a random window is a copy
out of the page cache, no decoding; docs/store.md)."""
DEFAULT_LAYOUT = "compact"
FAST_CODEC: tuple[str, int] | None = None
"""``fast``'s codec for FAST_ARRAYS: None = uncompressed (the measured winner for random
windows); ``("lz4hc", 5)`` is the earlier fast layout (Blosc
blocks of FAST_BLOCK bytes), which the loader still reads in part."""
FAST_BLOCK = 8192  # bytes: 2,048 samples of one channel (only with a FAST_CODEC)
FAST_ARRAYS = ("emg", "joint_angles")  # ctrl/act windows are resampled: that, not decoding, is their cost


def time_layout(time: np.ndarray, rate: float = SAMPLE_RATE) -> dict:
    """How a session's time is stored: ``regular`` (time[k] == start + k / rate, checked
    bit for bit in float64) or ``array`` (the exact float64 timestamps)."""
    time = np.asarray(time, dtype=np.float64)
    if len(time) and np.array_equal(time, time[0] + np.arange(len(time), dtype=np.float64) / rate):
        return {"storage": "regular", "start": float(time[0]), "rate_hz": float(rate), "formula": "time[k] = start + k / rate_hz (float64)"}
    return {"storage": "array", "rate_hz": float(rate), "array": "time"}


def regular_time(layout: dict, i0: int, i1: int) -> np.ndarray:
    """Samples i0..i1 of a regular time column: `start + k / rate_hz` in float64."""
    return layout["start"] + np.arange(i0, i1, dtype=np.float64) / layout["rate_hz"]


CHUNK_CRC32C = True
"""Every inner chunk ends its codec chain with Zarr v3's ``crc32c`` codec (4 bytes: the
CRC32C of the encoded chunk, checked by zarr-python and e2t's loader on every read). The
shard index keeps its own ``crc32c`` index codec (the sharding default). False writes
the earlier chains (for benchmarks and tests of old stores)."""


def array_spec(path: str, x: np.ndarray, layout: str = DEFAULT_LAYOUT) -> dict:
    """Chunks, shard and codecs of one array (the measured choice: docs/store.md). The
    inner chain is [transpose?, bytes, compressor?, crc32c] (`CHUNK_CRC32C`)."""
    from zarr.codecs import BloscCodec, Crc32cCodec, TransposeCodec, ZstdCodec

    rows = x.shape[0]
    if x.dtype == np.float32 and x.ndim == 2:
        long = LONG if (layout != "fast" and path in LONG_ARRAYS) else 1
        target = (CHUNK_SAMPLES if not path.startswith("tendon/") else CHUNK_FRAMES) * long
        filters = [TransposeCodec(order=(1, 0))]
        if layout == "fast" and path in FAST_ARRAYS:
            compressors = None if FAST_CODEC is None else [BloscCodec(cname=FAST_CODEC[0], clevel=FAST_CODEC[1], shuffle="shuffle", typesize=4, blocksize=FAST_BLOCK)]
        else:
            compressors = [BloscCodec(cname="zstd", clevel=BLOSC_LEVEL, shuffle="shuffle", typesize=4, blocksize=BLOSC_BLOCK * long)]
    elif x.dtype == np.float32:  # 1-D (tendon/tracking_error): byte shuffle halves what zstd alone leaves
        target = CHUNK_SAMPLES * 4 if not path.startswith("tendon/") else CHUNK_FRAMES * 4
        filters = []
        compressors = [BloscCodec(cname="zstd", clevel=BLOSC_LEVEL, shuffle="shuffle", typesize=4, blocksize=BLOSC_BLOCK)]
    elif x.dtype == np.float64:
        target = CHUNK_SAMPLES * 4 if not path.startswith("tendon/") else CHUNK_FRAMES * 4
        filters = []
        compressors = [BloscCodec(cname="zstd", clevel=BLOSC_LEVEL, shuffle="shuffle", typesize=8, blocksize=BLOSC_BLOCK)]
    else:  # bool, uint8
        target = CHUNK_SAMPLES * 16 if not path.startswith("tendon/") else CHUNK_FRAMES * 16
        filters = []
        compressors = [ZstdCodec(level=3)]
    if CHUNK_CRC32C:
        compressors = [*(compressors or []), Crc32cCodec()]  # type: ignore[list-item]
    chunk = max(1, min(target, rows))
    if layout == "fast" and path in FAST_ARRAYS and FAST_CODEC is None and rows > chunk:
        chunk = -(-rows // -(-rows // chunk))  # uncompressed: equal chunks, the last one barely padded
    shard = max(chunk, -(-rows // chunk) * chunk)
    dims = {
        "emg": ("time", "channel"),
        "joint_angles": ("time", "joint"),
        "ik_valid": ("time",),
        "time": ("time",),
        "tendon/ctrl": ("frame", "muscle"),
        "tendon/act": ("frame", "muscle"),
        "tendon/joint_angles": ("frame", "joint"),
        "tendon/status": ("frame",),
        "tendon/valid": ("frame",),
        "tendon/tracking_error": ("frame",),
        "tendon/time": ("frame",),
        "tendon/keyframe": ("keyframe",),
        "tendon/keyframe_qpos": ("keyframe", "qpos"),
        "tendon/keyframe_qvel": ("keyframe", "qvel"),
        "tendon/keyframe_act": ("keyframe", "muscle"),
    }.get(path)
    fill = np.nan if x.dtype.kind == "f" and path.startswith("tendon/") else (False if x.dtype == bool else 0)
    return {
        "chunks": (chunk, *x.shape[1:]),
        "shards": (shard, *x.shape[1:]),
        "filters": filters,
        "compressors": compressors,
        "dimension_names": dims,
        "fill_value": fill,
    }


ARRAY_ATTRS = {
    "emg": lambda p: {"channels": list(EMG_NAMES), "rate_hz": SAMPLE_RATE, "units": "as in the source (high-pass filtered sEMG)"},
    "joint_angles": lambda p: {"joints": list(JOINT_NAMES), "rate_hz": SAMPLE_RATE, "units": "rad"},
    "ik_valid": lambda p: {"rate_hz": SAMPLE_RATE, "meaning": "false where all 20 joint angles are within 1e-6 rad of zero (IK failure)"},
    "time": lambda p: {"units": "unix seconds", "rate_hz": SAMPLE_RATE},
    "tendon/ctrl": lambda p: {"muscles": p.tendon_attrs["muscles"], "meaning": "control applied from frame k to k+1", "units": "1", "keep_bits": p.tendon_attrs["keep_bits"]},
    "tendon/act": lambda p: {"muscles": p.tendon_attrs["muscles"], "meaning": "muscle activation at frame k", "units": "1", "keep_bits": p.tendon_attrs["keep_bits"]},
    "tendon/joint_angles": lambda p: {"joints": list(JOINT_NAMES), "meaning": "achieved (simulated) pose, emg2pose order", "units": "rad", "keep_bits": p.tendon_attrs["keep_bits"]},
    "tendon/status": lambda p: {"codes": p.tendon_attrs["status_codes"]},
    "tendon/valid": lambda p: {"meaning": "frame simulated (inside a valid run); tendon outputs are NaN elsewhere"},
    "tendon/time": lambda p: {"units": "unix seconds", "rate_hz": p.tendon_attrs["rate_hz"]},
    "tendon/tracking_error": lambda p: {"meaning": "per frame, the largest |achieved - conditioned reference| over the 20 joints", "units": "deg"},
    "tendon/keyframe": lambda p: {"meaning": "model frames of the stored start states (first frame of every valid run, then every attributes['keyframes']['every'] frames)"},
    "tendon/keyframe_qpos": lambda p: {"meaning": "exact MyoHand qpos at each keyframe (MuJoCo order)", "units": "rad"},
    "tendon/keyframe_qvel": lambda p: {"meaning": "exact MyoHand qvel at each keyframe (MuJoCo order)", "units": "rad/s"},
    "tendon/keyframe_act": lambda p: {"muscles": p.tendon_attrs["muscles"], "meaning": "exact muscle activation at each keyframe", "units": "1"},
}
"""The attributes each array is written with, by path, from its `SessionPayload` (its
``write_id`` is added by `e2t.store.write`)."""
