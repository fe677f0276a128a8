"""An emg2pose dataset folder: metadata.csv read strictly (`read_metadata`), the splits
(`split_filter`), and the folder's files reconciled with its rows (`open_source`)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import polars as pl

from e2t.dataformat import GENERALIZATIONS, SPLITS, split_filter
from e2t.errors import SourceError
from e2t.source.emg2pose import Session, read_session

METADATA_NAMES = ("metadata.csv", "emg2pose_metadata.csv")


@dataclass(frozen=True)
class Problem:
    """Something wrong with a dataset that does not stop the rest from being read."""

    path: str
    message: str
    level: str = "warning"  # "warning": reconciled or skipped; "error": unusable

    def __str__(self) -> str:
        return f"{self.level}: {self.path}: {self.message}"


_BOOL_COLUMNS = ("held_out_user", "held_out_stage", "moving_hand_bool")
_REQUIRED_COLUMNS = ("filename", "split")


def read_metadata(path: str | os.PathLike) -> tuple[pl.DataFrame, list[Problem]]:
    """metadata.csv -> (DataFrame, problems). Strict on the key columns."""
    path = os.fspath(path)
    try:
        df = pl.read_csv(path, infer_schema_length=0)  # all strings; typed below
    except Exception as e:  # polars raises several kinds for unreadable CSV
        raise SourceError(path, f"not a readable CSV file: {e}") from None
    missing = [c for c in _REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise SourceError(path, f"missing column(s) {missing} (has {df.columns})")
    problems: list[Problem] = []
    casts = []
    for c in df.columns:
        if c in _BOOL_COLUMNS or c.startswith("held_out"):
            casts.append(
                pl.col(c).str.strip_chars().str.to_lowercase().replace_strict(
                    {"true": True, "false": False, "1": True, "0": False, "": None}, default=None,
                    return_dtype=pl.Boolean,
                )
            )
        elif c in ("start", "end"):
            casts.append(pl.col(c).cast(pl.Float64, strict=False))
        else:
            casts.append(pl.col(c).str.strip_chars())
    df = df.with_columns(casts)
    df = df.with_columns(pl.col("filename").str.replace(r"\.hdf5$", ""))
    for c in ("user", "session", "stage", "side", "generalization"):
        if c not in df.columns:
            df = df.with_columns(pl.lit(None, dtype=pl.String).alias(c))
    if df["generalization"].dtype != pl.String:
        df = df.with_columns(pl.col("generalization").cast(pl.String))
    df = df.with_columns(pl.when(pl.col("generalization") == "").then(None).otherwise(pl.col("generalization")).alias("generalization"))

    bad_split = df.filter(~pl.col("split").is_in(SPLITS) | pl.col("split").is_null())
    for r in bad_split.iter_rows(named=True):
        problems.append(Problem(path, f"row {r['filename']!r}: split {r['split']!r} is not one of {SPLITS}; row dropped"))
    bad_gen = df.filter(pl.col("generalization").is_not_null() & ~pl.col("generalization").is_in(GENERALIZATIONS))
    for r in bad_gen.iter_rows(named=True):
        problems.append(Problem(path, f"row {r['filename']!r}: generalization {r['generalization']!r} is not one of {GENERALIZATIONS}"))
    dup = df.filter(pl.col("filename").is_duplicated())["filename"].unique().sort()
    for name in dup:
        problems.append(Problem(path, f"filename {name!r} appears in more than one row; the first is used"))
    df = df.filter(pl.col("split").is_in(SPLITS)).unique("filename", keep="first", maintain_order=True)
    return df, problems


@dataclass
class Source:
    """An emg2pose dataset folder: its files and metadata, reconciled.

    `metadata` has one row per session present both as a file and as a metadata row,
    with a ``path`` column. Everything that did not reconcile is in `problems`.
    """

    root: str
    metadata: pl.DataFrame
    problems: list[Problem] = field(default_factory=list)
    metadata_path: str | None = None
    absent: pl.DataFrame | None = None
    """metadata.csv's rows that have no file in the folder (reported in `problems` too)."""

    def select(
        self, split: str | None = None, generalization: str | None = None, where: pl.Expr | None = None, *,
        users=None, sessions=None, absent: bool = False,
    ) -> pl.DataFrame:
        """Rows of a split / generalization group, optionally only those of some users, or
        of some sessions (by file name or by emg2pose session), filtered further by `where`.
        With `absent`, the same selection among the rows that have no file."""
        df = self.metadata if not absent else (self.absent if self.absent is not None else self.metadata.clear())
        df = df.filter(split_filter(split, generalization))
        if users:
            df = df.filter(pl.col("user").is_in(list(users)))
        if sessions:
            names = list(sessions)
            df = df.filter(pl.col("filename").is_in(names) | pl.col("session").is_in(names))
        return df.filter(where) if where is not None else df

    def paths(self, **selection) -> list[str]:
        """The file paths of the rows `select(**selection)` gives."""
        return self.select(**selection)["path"].to_list()

    def row(self, filename: str) -> dict:
        """The metadata row of a session (by file name without `.hdf5`); KeyError if there is none."""
        rows = self.metadata.filter(pl.col("filename") == filename)
        if rows.height == 0:
            raise KeyError(f"no session {filename!r} in {self.root}")
        return rows.row(0, named=True)

    def read(self, filename: str, start: float | None = None, end: float | None = None) -> Session:
        """Read a session of the folder by name, its metadata row reconciled (`read_session`)."""
        r = self.row(filename)
        return read_session(r["path"], start, end, row=r)

    def __len__(self) -> int:
        return self.metadata.height


def _scan(root: Path) -> tuple[dict[str, Path], list[Problem]]:
    files: dict[str, Path] = {}
    problems: list[Problem] = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "ground_truth")
        for name in sorted(filenames):
            if name.startswith("._") or name.startswith("."):
                continue
            if not name.endswith(".hdf5"):
                continue
            p = Path(dirpath) / name
            stem = name[: -len(".hdf5")]
            if stem in files:
                problems.append(Problem(str(p), f"same file name as {files[stem]}; this one is ignored"))
                continue
            files[stem] = p
    return files, problems


def open_source(root: str | os.PathLike) -> Source:
    """Scan an emg2pose dataset folder and reconcile its files with metadata.csv.

    Files without a metadata row and rows without a file are reported in
    ``.problems``, not fatal. A folder without metadata.csv is an error.
    """
    root_path = Path(root)
    if not root_path.is_dir():
        raise SourceError(root_path, "not a directory")
    meta_path = next((root_path / n for n in METADATA_NAMES if (root_path / n).is_file()), None)
    if meta_path is None:
        raise SourceError(root_path, f"no metadata file ({' or '.join(METADATA_NAMES)}) in the dataset folder")
    df, problems = read_metadata(meta_path)
    files, scan_problems = _scan(root_path)
    problems.extend(scan_problems)
    listed = set(df["filename"].to_list())
    for stem, p in files.items():
        if stem not in listed:
            problems.append(Problem(str(p), "file has no row in the metadata; skipped"))
    for stem in df["filename"].to_list():
        if stem not in files:
            problems.append(Problem(str(root_path / f"{stem}.hdf5"), "metadata row has no file; skipped"))
    present = df.filter(pl.col("filename").is_in(list(files)))
    present = present.with_columns(
        pl.col("filename").replace_strict({k: str(v) for k, v in files.items()}, default=None).alias("path")
    )
    absent = df.filter(~pl.col("filename").is_in(list(files)))
    return Source(root=str(root_path), metadata=present, problems=problems, metadata_path=str(meta_path), absent=absent)
