"""The command line of `e2t convert`, `e2t validate`, `e2t info`."""

from __future__ import annotations

from pathlib import Path
from typing import Any
import argparse
import dataclasses

from e2t import store as st
from e2t.convert.validate import validate
from e2t.store.info import info
from e2t.convert.driver import convert
from e2t.errors import ConvertError


def _bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


def _param_fields() -> list[tuple[str, type, Any, str]]:
    from e2t.tendon.params import Params

    out = []
    default = Params()
    for f in dataclasses.fields(Params):
        if f.name in ("preset", "ctrl_bits"):  # ctrl_bits follows --keep-bits
            continue
        v = getattr(default, f.name)
        typ = _bool if isinstance(v, bool) else type(v) if isinstance(v, (int, float, str)) else str
        out.append((f.name, typ, v, ""))
    return out


def _names(values: list[str] | None) -> list[str] | None:
    """--sessions/--users values: repeated, comma-separated, or @file with one a line."""
    if not values:
        return None
    out: list[str] = []
    for v in values:
        if v.startswith("@"):
            try:
                out.extend(line.strip() for line in Path(v[1:]).read_text().splitlines() if line.strip() and not line.startswith("#"))
            except OSError as e:
                raise ConvertError(f"{v[1:]}: cannot read the list: {e.strerror}") from None
        else:
            out.extend(x.strip() for x in v.split(",") if x.strip())
    return out


def _cmd_convert(args: argparse.Namespace) -> int:
    overrides = {name: getattr(args, f"p_{name}") for name, *_ in _param_fields() if getattr(args, f"p_{name}", None) is not None}
    rep = convert(
        args.src,
        args.dst,
        sessions=_names(args.sessions),
        users=_names(args.users),
        split=args.split,
        generalization=args.generalization,
        limit=args.limit,
        preset=args.preset,
        params=overrides,
        keep_bits=args.keep_bits,
        layout=args.layout,
        workers=args.workers,
        strict=args.strict,
        overwrite=args.overwrite,
        progress=not args.quiet,
        scheduler=args.scheduler,
        joint_map=args.joint_map,
        allow_external=args.allow_external,
    )
    print(rep.table())
    return rep.exit_code


def _cmd_validate(args: argparse.Namespace) -> int:
    rep = validate(args.dst, source=args.source, quick=args.quick)
    print(rep.text())
    return 0 if rep.ok else 1


def _cmd_info(args: argparse.Namespace) -> int:
    print(info(args.dst))
    return 0


def add_commands(subparsers) -> None:
    """Add ``convert``, ``validate`` and ``info`` to an argparse subparsers object."""
    from e2t.tendon.params import DEFAULT_PRESET, PRESETS

    c = subparsers.add_parser(
        "convert",
        help="convert an emg2pose dataset folder into an e2t (Zarr v3) store",
        description="Convert an emg2pose dataset folder into an e2t store. Resumable: run it again to finish "
        "or update (only sessions that are missing, or whose source or parameters changed, are converted).",
    )
    c.add_argument("src", help="emg2pose dataset folder (HDF5 files + metadata.csv)")
    c.add_argument("dst", help="store: a local path or an fsspec URL (file://, memory://, s3://, ...)")
    sel = c.add_argument_group("selection")
    sel.add_argument("--sessions", action="append", metavar="NAMES", help="file stems or session ids, comma-separated, repeatable, or @FILE")
    sel.add_argument("--users", action="append", metavar="USERS", help="user ids, comma-separated, repeatable, or @FILE")
    sel.add_argument("--split", choices=("train", "val", "test"))
    sel.add_argument("--generalization", choices=("user", "stage", "user_stage"), help="test-set group")
    sel.add_argument("--limit", type=int, help="at most this many sessions (the first of the selection)")
    tp = c.add_argument_group("tendon method")
    tp.add_argument("--preset", choices=sorted(PRESETS), default=DEFAULT_PRESET, help=f"default {DEFAULT_PRESET}")
    for name, typ, default, _ in _param_fields():
        tp.add_argument(f"--{name.replace('_', '-')}", dest=f"p_{name}", type=typ, default=None, metavar=type(default).__name__.upper(), help=f"(the preset's value unless given; track: {getattr(PRESETS[DEFAULT_PRESET], name)!r})")
    tp.add_argument("--layout", choices=st.LAYOUTS, default=st.DEFAULT_LAYOUT, help="array codecs: compact (default, smallest) or fast (EMG and joint angles uncompressed: random windows need no decoding, fastest when the data exceeds the loader cache; the store is ~1.5x larger; docs/store.md)")
    tp.add_argument("--joint-map", default="calibrated", metavar="calibrated|identity|FILE", help="emg2pose -> MyoHand joint map: calibrated (default, docs/joint-map.md), identity (the paper's public code) or a JSON file from e2t calibrate-joints")
    tp.add_argument("--keep-bits", type=int, default=st.DEFAULT_KEEP_BITS, help=f"mantissa bits kept in the float32 tendon outputs, 1..23 (default {st.DEFAULT_KEEP_BITS}; 23 = all)")
    run = c.add_argument_group("run")
    run.add_argument("--workers", type=int, default=None, help="worker processes (default: the cores; 0: in this process)")
    run.add_argument("--scheduler", default=None, metavar="ADDR", help="run on a Dask cluster: tcp://HOST:PORT of its scheduler, or 'local' (needs e2t[dask])")
    run.add_argument("--strict", action="store_true", help="stop at the first failure")
    run.add_argument("--overwrite", action="store_true", help="delete an existing e2t store at DST and start anew (only once this run holds the store's lock)")
    run.add_argument("--allow-external", action="store_true", help="read session files whose data lie partly in other files (HDF5 external links, external storage, virtual datasets; refused by default); their bytes are then part of the recorded checksum")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_convert)

    v = subparsers.add_parser("validate", help="check an e2t store: completeness, shapes, dtypes, checksums, NaN")
    v.add_argument("dst", help="store path or URL")
    v.add_argument("--source", help="also check that the source files in this folder still match their checksums")
    v.add_argument("--quick", action="store_true", help="metadata only: do not read the arrays")
    v.set_defaults(func=_cmd_validate)

    i = subparsers.add_parser("info", help="summarise an e2t store: sessions and hours by split, failures, fidelity")
    i.add_argument("dst", help="store path or URL")
    i.set_defaults(func=_cmd_info)
