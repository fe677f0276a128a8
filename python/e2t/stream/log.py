"""Reading a stream log (`e2t stream --log`: one CSV row per chunk), without torch."""

from __future__ import annotations

from e2t.errors import StreamError

COLUMNS = ("received", "samples", "outputs", "compute_ms", "age_ms")


def read_log(path):
    """The log as a Polars frame; a StreamError naming the file if it is not one."""
    import polars as pl

    try:
        df = pl.read_csv(path)
    except (OSError, pl.exceptions.PolarsError) as e:
        raise StreamError(f"{path}: not a readable stream log ({e})") from None
    missing = set(COLUMNS) - set(df.columns)
    if missing:
        raise StreamError(f"{path}: not a stream log (no {', '.join(sorted(missing))} column)")
    return df


__all__ = ["COLUMNS", "read_log"]
