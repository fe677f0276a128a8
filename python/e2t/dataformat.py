"""What every stage knows of emg2pose's data, and nothing else: its 16 EMG channels, its
20 joint angles (their names, in file order), its 2 kHz sample rate, and its splits.
Defined here, below every stage, so that the store and the loader need neither the hand
model (`e2t.hand`) nor the source reader (`e2t.source`); those re-export them."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import polars as pl

JOINT_NAMES: tuple[str, ...] = (
    "THUMB_CMC_FE", "THUMB_CMC_AA", "THUMB_MCP_FE", "THUMB_IP_FE",
    *(f"{f}_{j}" for f in ("INDEX", "MIDDLE", "RING", "PINKY")
      for j in ("MCP_AA", "MCP_FE", "PIP_FE", "DIP_FE")),
)  # fmt: skip
"""The 20 emg2pose joint angles, in file order."""

EMG_CHANNELS: int = 16
SAMPLE_RATE: float = 2000.0
SPLITS = ("train", "val", "test")
GENERALIZATIONS = ("user", "stage", "user_stage")


def split_filter(split: str | None = None, generalization: str | None = None) -> pl.Expr:
    """A Polars filter for an emg2pose split (train / val / test) and, for the test set,
    a generalization group (user / stage / user_stage)."""
    import polars as pl

    expr = pl.lit(True)
    if split is not None:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        expr = expr & (pl.col("split") == split)
    if generalization is not None:
        if generalization not in GENERALIZATIONS:
            raise ValueError(f"generalization must be one of {GENERALIZATIONS}, got {generalization!r}")
        expr = expr & (pl.col("generalization") == generalization)
    return expr
