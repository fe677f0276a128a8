"""`e2t validate`: a store checked against its own records (shapes, dtypes, checksums,
NaN where outputs must be, the manifest against the groups, start states), and
optionally against its source files."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field

import numpy as np
import polars as pl

import e2t.store as st
from e2t.errors import SourceError


@dataclass
class ValidationReport:
    url: str
    problems: list[str] = field(default_factory=list)
    sessions_checked: int = 0
    arrays_checked: int = 0
    bytes_read: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.problems

    def text(self) -> str:
        head = f"e2t validate: {self.url}: {self.sessions_checked} sessions, {self.arrays_checked} arrays, {self.bytes_read / 1e6:,.1f} MB read in {self.seconds:.1f} s"
        if self.ok:
            return head + "\nok: no problems"
        return head + f"\n{len(self.problems)} problem(s):\n" + "\n".join(f"  {p}" for p in self.problems)


def _check_session(loc: st.Location, row: dict, marker: dict, quick: bool, rep: ValidationReport) -> None:
    name = row["filename"]
    P = rep.problems.append
    where = f"sessions/{name}"
    if marker.get("params_hash") != row.get("params_hash"):
        P(f"{where}: parameter hash {marker.get('params_hash')} differs from the manifest's {row.get('params_hash')}")
    if (marker.get("source") or {}).get("sha256") != row.get("source_sha256"):
        P(f"{where}: source checksum in the group differs from the manifest's")
    if marker.get("write_id") != row.get("write_id"):
        P(f"{where}: the group's write_id {marker.get('write_id')} differs from the manifest's {row.get('write_id')} (written after the manifest, or the manifest is stale)")
    try:
        want = json.loads(row.get("arrays") or "{}")
    except ValueError:
        P(f"{where}: the manifest's 'arrays' column is not valid JSON")
        return
    if not want:
        P(f"{where}: the manifest lists no arrays")
        return
    if want != marker.get("arrays"):
        P(f"{where}: the arrays listed in the manifest differ from those in the group's attributes")
    for need in (*st.SOURCE_ARRAYS, *st.TENDON_ARRAYS):
        if need not in want:
            P(f"{where}: the manifest lists no '{need}' array")
    try:
        g = loc.group(st.session_key(name), mode="r")
    except Exception as e:
        P(f"{where}: cannot open the group: {type(e).__name__}: {e}")
        return
    data: dict[str, np.ndarray] = {}
    for path, spec in want.items():
        raw = loc.read_bytes(f"{st.session_key(name)}/{path}/zarr.json")
        if raw is None:
            P(f"{where}/{path}: array missing")
            continue
        try:  # the document first, bounded: a bad one is named, never a KeyError or an allocation
            st.check_array_meta(raw, f"{where}/{path}", write_id=marker.get("write_id") if marker.get("array_identity") == "write_id" else None)
            st.check_array_meta_digests(where, marker, {path: raw})
        except st.StoreError as e:
            P(f"{where}/{path}: {e.problem}")
            continue
        try:
            a = g[path]
        except KeyError:
            P(f"{where}/{path}: array missing")
            continue
        except Exception as e:
            P(f"{where}/{path}: unreadable metadata: {type(e).__name__}: {e}")
            continue
        rep.arrays_checked += 1
        if list(a.shape) != list(spec["shape"]):
            P(f"{where}/{path}: shape {tuple(a.shape)}, the manifest says {tuple(spec['shape'])}")
            continue
        if str(a.dtype) != spec["dtype"]:
            P(f"{where}/{path}: dtype {a.dtype}, the manifest says {spec['dtype']}")
            continue
        if quick:
            continue
        odd = _not_regular(loc, f"{st.session_key(name)}/{path}")
        if odd:
            P(f"{where}/{path}: {odd} (a store holds only regular files and folders)")
            continue
        try:
            x = np.asarray(a[...])
        except Exception as e:
            P(f"{where}/{path}: cannot read the data: {type(e).__name__}: {e}")
            continue
        rep.bytes_read += x.nbytes
        if st.array_sha256(x) != spec.get("sha256"):
            P(f"{where}/{path}: checksum mismatch (the data differ from what was written)")
        data[path] = x
    if quick:
        return
    samples, frames = row.get("samples"), row.get("frames")
    if "emg" in data and samples is not None and data["emg"].shape[0] != samples:
        P(f"{where}: emg has {data['emg'].shape[0]} samples, the manifest says {samples}")
    for k in ("emg", "joint_angles", "time"):
        if k in data and not np.all(np.isfinite(data[k])):
            P(f"{where}/{k}: NaN or inf values ({int(np.sum(~np.isfinite(data[k])))} of {data[k].size})")
    if "joint_angles" in data and "ik_valid" in data:
        from e2t.source.emg2pose import ik_valid

        if not np.array_equal(ik_valid(data["joint_angles"]), data["ik_valid"]):
            P(f"{where}/ik_valid: disagrees with the IK-failure rule applied to joint_angles")
        if row.get("ik_runs_start") is not None and list(st.runs_of(data["ik_valid"])) != [list(row["ik_runs_start"]), list(row["ik_runs_len"])]:
            P(f"{where}: the manifest's ik_runs disagree with ik_valid")
    if "tendon/valid" in data and samples is not None and row.get("tendon_runs_start") is not None:
        runs = st.runs_of(np.repeat(data["tendon/valid"], 4)[:samples])
        if list(runs) != [list(row["tendon_runs_start"]), list(row["tendon_runs_len"])]:
            P(f"{where}: the manifest's tendon_runs disagree with tendon/valid")
    if "time" in data and data["time"].size > 1 and not np.all(np.diff(data["time"]) > 0):
        P(f"{where}/time: not strictly increasing")
    valid = data.get("tendon/valid")
    if valid is not None:
        if frames is not None and valid.shape[0] != frames:
            P(f"{where}/tendon: {valid.shape[0]} frames, the manifest says {frames}")
        if samples is not None and valid.shape[0] != -(-samples // 4):
            P(f"{where}/tendon: {valid.shape[0]} frames for {samples} samples (expected {-(-samples // 4)})")
        for k in ("tendon/ctrl", "tendon/act", "tendon/joint_angles"):
            x = data.get(k)
            if x is None:
                continue
            nan = np.isnan(x).any(axis=1)
            bad_in = int(np.sum(nan & valid))
            if bad_in:
                P(f"{where}/{k}: NaN in {bad_in} valid frame(s)")
            bad_out = int(np.sum(~np.isnan(x).all(axis=1) & ~valid))
            if bad_out:
                P(f"{where}/{k}: values in {bad_out} masked frame(s) (expected NaN)")
            if not np.all(np.isfinite(x[valid])):
                P(f"{where}/{k}: inf values in valid frames")
            if k != "tendon/joint_angles" and valid.any() and (np.nanmin(x[valid]) < 0 or np.nanmax(x[valid]) > 1):
                P(f"{where}/{k}: values outside [0, 1]")
        status = data.get("tendon/status")
        if status is not None:
            from e2t.tendon.params import QP_STATUS

            if np.any(status >= len(QP_STATUS)):
                P(f"{where}/tendon/status: codes outside 0..{len(QP_STATUS) - 1}")
            masked = status == QP_STATUS.index("masked")
            if not np.array_equal(masked, ~valid):
                P(f"{where}/tendon/status: 'masked' frames differ from ~valid ({int(np.sum(masked != ~valid))} frames)")
        _check_keyframes(data, valid, f"{where}/tendon", P)


def _check_keyframes(data: dict, valid: np.ndarray, where: str, P) -> None:
    """The start states (e2t.tendon.simulate), when the session has them: frames inside valid
    runs, increasing, every run's first frame among them; states finite, one per frame."""
    kf = data.get("tendon/keyframe")
    if kf is None:
        return
    if np.any(kf < 0) or np.any(kf >= len(valid)):
        P(f"{where}/keyframe: frames outside 0..{len(valid) - 1}")
        return
    if np.any(np.diff(kf) <= 0):
        P(f"{where}/keyframe: not strictly increasing")
    if not valid[kf].all():
        P(f"{where}/keyframe: {int(np.sum(~valid[kf]))} keyframe(s) outside valid runs")
    starts, _ = st.runs_of(valid)
    if not np.isin(starts, kf).all():
        P(f"{where}/keyframe: the first frame of {int(np.sum(~np.isin(starts, kf)))} valid run(s) has no start state")
    for k in ("tendon/keyframe_qpos", "tendon/keyframe_qvel", "tendon/keyframe_act"):
        x = data.get(k)
        if x is None:
            P(f"{where}: {k.split('/', 1)[1]} missing beside keyframe")
        elif x.shape[0] != len(kf) or not np.all(np.isfinite(x)):
            P(f"{where}/{k.split('/', 1)[1]}: {x.shape[0]} rows for {len(kf)} keyframes, or NaN/inf values")
        elif k.endswith("act") and x.size and (x.min() < 0 or x.max() > 1):
            P(f"{where}/keyframe_act: activations outside [0, 1]")


def validate(url: str | os.PathLike, *, source: str | os.PathLike | None = None, quick: bool = False, storage_options: dict | None = None) -> ValidationReport:
    """Check a store: every ``ok`` session's group is complete, agrees with its manifest
    row (parameters, source checksum, arrays, shapes, dtypes), its data match their
    checksums (unless `quick`), no NaN outside masked frames; no group without a row;
    and, with `source`, that the source files still have the recorded checksums."""
    t0 = time.perf_counter()
    url = os.fspath(url)
    rep = ValidationReport(url=url)
    try:
        loc = st.Location(url, storage_options, read_only=True)
    except st.StoreError as e:
        rep.problems.append(str(e))
        return rep
    if st.read_root_attrs(loc) is None:
        rep.problems.append(f"{url}: not an e2t store (no zarr.json with e2t attributes at its root)")
        return rep
    try:
        man = st.read_manifest(loc)
    except st.StoreError as e:
        rep.problems.append(str(e))
        return rep
    P = rep.problems.append
    missing_cols = [c for c in ("filename", "status", "params_hash", "source_sha256", "arrays") if c not in man.columns]
    if missing_cols:
        P(f"{url}/{st.MANIFEST}: missing column(s) {missing_cols}")
        return rep
    dup = man.filter(pl.col("filename").is_duplicated())["filename"].unique().to_list()
    for n in dup:
        P(f"{st.MANIFEST}: filename {n!r} appears in more than one row")
    bad_status = man.filter(~pl.col("status").is_in(list(st.STATUSES)))
    for r in bad_status.iter_rows(named=True):
        P(f"{st.MANIFEST}: {r['filename']}: unknown status {r['status']!r}")
    groups = set(st.list_session_groups(loc))
    names = sorted(set(man["filename"].to_list()) | groups)
    markers = st.read_markers(loc, names)
    rows = {r["filename"]: r for r in man.iter_rows(named=True)}
    src_files: dict[str, str] = {}
    if source is not None:
        from e2t.source.metadata import open_source

        try:
            s = open_source(source)
            src_files = dict(zip(s.metadata["filename"].to_list(), s.metadata["path"].to_list()))
        except SourceError as e:
            P(f"--source: {e}")
    for name in names:
        row, marker = rows.get(name), markers.get(name)
        where = f"sessions/{name}"
        if row is None:
            P(f"{where}: group without a manifest row" + ("" if marker else " (and incomplete: left by an interrupted run)"))
            continue
        status = row["status"]
        if status == "ok":
            rep.sessions_checked += 1
            if marker is None:
                P(f"{where}: manifest says ok but the group is " + ("incomplete (interrupted write)" if name in groups else "missing"))
                continue
            _check_session(loc, row, marker, quick, rep)
            if source is not None and src_files:
                p = src_files.get(name)
                if p is None:
                    P(f"{where}: no source file for it under {source}")
                else:
                    from e2t.source.files import source_checksum

                    try:
                        sha, _ = source_checksum(p, allow_external=True)  # the same bytes convert checksummed
                    except SourceError as e:
                        P(f"{where}: cannot check the source: {e}")
                    else:
                        if sha != row.get("source_sha256"):
                            P(f"{where}: the source file {p} has changed since conversion (checksum differs)")
        elif status == "pending":
            P(f"{where}: pending (a conversion was interrupted); run e2t convert again")
        elif marker is not None:
            P(f"{where}: manifest says {status} but a complete group exists")
        elif name in groups:
            P(f"{where}: manifest says {status} and a partial group is left")
    rep.seconds = time.perf_counter() - t0
    return rep


def _not_regular(loc, key: str) -> str | None:
    """What under a local store's `key` is not a regular file or a folder (zarr-python
    would open a FIFO there and wait forever), or None."""
    import stat

    from e2t.regular import is_local, kind

    if not (loc.fs is None or is_local(loc.fs)):
        return None
    root = loc.path(key)
    for d, dirs, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            try:
                mode = os.lstat(p).st_mode
            except OSError:
                continue
            if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode) and os.path.isfile(p)):
                return f"{os.path.relpath(p, root)} is {kind(mode)}"
    return None
