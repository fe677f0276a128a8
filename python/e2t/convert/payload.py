"""One converted session as the store writes it: its arrays and attributes computed
from a source session and its tendon result (`session_payload`). Here, not in the
store, because it knows the tendon loop's outputs and the simulation's start states."""

from __future__ import annotations

import uuid

import numpy as np

from e2t.hand.myohand import JOINT_NAMES, SAMPLE_RATE
from e2t.store.common import EMG_NAMES, SESSION_FORMAT, array_sha256, e2t_version, jsonable, utcnow
from e2t.store.layout import DEFAULT_LAYOUT, regular_time, time_layout
from e2t.store.payload import DEFAULT_KEEP_BITS, SessionPayload, round_mantissa


def session_payload(session, result, *, row: dict, source: dict, params: dict, phash: str, keep_bits: int = DEFAULT_KEEP_BITS, layout: str = DEFAULT_LAYOUT) -> SessionPayload:
    """Arrays and attributes of one converted session (`session`: an e2t.Session;
    `result`: its e2t.tendon.loop.TendonResult)."""
    from e2t.tendon.params import QP_STATUS

    name = session.meta.filename
    time = np.asarray(session.time, dtype=np.float64)
    factor = int(result.report.get("model", {}).get("factor", 4))
    t_layout = time_layout(time)
    n = len(result.time)
    if n != -(-len(time) // factor):
        raise ValueError(f"the tendon result has {n} frames for {len(time)} samples (expected ceil(T/{factor}))")
    for k, w in (("ctrl", None), ("act", None), ("joint_angles", len(JOINT_NAMES)), ("valid", 0), ("status", 0)):
        shape = np.shape(getattr(result, k))
        if shape[0] != n or (w == 0 and len(shape) != 1) or (w and shape[1:] != (w,)):
            raise ValueError(f"the tendon result's {k} has shape {shape} for {n} frames")
    arrays: dict[str, np.ndarray] = {
        "emg": np.ascontiguousarray(session.emg, dtype=np.float32),
        "joint_angles": np.ascontiguousarray(session.joint_angles, dtype=np.float32),
        "ik_valid": np.ascontiguousarray(session.ik_valid, dtype=bool),
    }
    if t_layout["storage"] == "array":
        arrays["time"] = time
    valid = np.asarray(result.valid, dtype=bool)
    for k in ("ctrl", "act", "joint_angles"):
        y = round_mantissa(getattr(result, k), keep_bits)
        y[~valid] = np.nan  # the contract: NaN outside valid frames, nowhere else
        arrays[f"tendon/{k}"] = y
    arrays["tendon/status"] = np.ascontiguousarray(result.status, dtype=np.uint8)
    arrays["tendon/valid"] = valid
    if getattr(result, "tracking_error", None) is not None:  # the worst joint's departure per frame (deg)
        te = np.asarray(result.tracking_error, dtype=np.float32).copy()
        te[~valid] = np.nan
        arrays["tendon/tracking_error"] = te
    from e2t.tendon.simulate import keyframe_arrays, keyframe_attrs

    keyframes = keyframe_arrays(result)  # exact start states for simulations (e2t.tendon.simulate)
    arrays.update(keyframes)
    tendon_rate = SAMPLE_RATE / factor
    if t_layout["storage"] == "regular" and np.array_equal(np.asarray(result.time, dtype=np.float64), regular_time({"start": t_layout["start"], "rate_hz": tendon_rate}, 0, n)):
        tt_layout = {"storage": "regular", "start": t_layout["start"], "rate_hz": tendon_rate, "formula": "time[k] = start + k / rate_hz (float64)"}
    else:
        tt_layout = {"storage": "array", "rate_hz": tendon_rate, "array": "time"}
        arrays["tendon/time"] = np.ascontiguousarray(result.time, dtype=np.float64)
    muscles = list(getattr(result, "muscle_names", ()) or ())
    arrays_doc = {k: {"shape": list(v.shape), "dtype": str(v.dtype), "sha256": array_sha256(v)} for k, v in arrays.items()}
    report = jsonable(result.report)
    attrs = {
        "format": SESSION_FORMAT,
        "complete": True,
        "filename": name,
        "samples": int(len(time)),
        "frames": int(n),
        "rate_hz": SAMPLE_RATE,
        "time": t_layout,
        "source": jsonable(source),
        "params": jsonable(params),
        "params_hash": phash,
        "keep_bits": int(keep_bits),
        "layout": layout,
        "arrays": arrays_doc,
        "channels": list(EMG_NAMES),
        "joints": list(JOINT_NAMES),
        "muscles": muscles,
        "warnings": list(session.meta.warnings),
        "e2t_version": e2t_version(),
        "converted_at": utcnow(),
        "write_id": uuid.uuid4().hex,  # this version's identity: the manifest row carries the same (Store.session checks)
        "array_identity": "write_id",  # every array's attributes carry this write_id: readers refuse an array of another version or session
        "row": jsonable(row),
    }
    tendon_attrs = {
        "rate_hz": tendon_rate,
        "factor": factor,
        "frames": int(n),
        "time": tt_layout,
        "frame_to_sample": f"frame k is at source sample {factor}*k",
        "muscles": muscles,
        "joints": list(JOINT_NAMES),
        "status_codes": list(QP_STATUS),
        "keep_bits": int(keep_bits),
        "nan_outside_valid": True,
        "report": report,
        "runs": jsonable(result.runs),
    }
    if keyframes:
        tendon_attrs["keyframes"] = keyframe_attrs()
    return SessionPayload(name=name, arrays=arrays, attrs=attrs, tendon_attrs=tendon_attrs, layout=layout)
