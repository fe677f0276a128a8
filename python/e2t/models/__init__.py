"""The paper's baseline networks (PyTorch; imported only when used).

- `e2t.models.tds`: the Time-Depth Separable convolutional network (emg2pose's TDS) and
  a `Regressor` for the benchmark tasks of `e2t.tasks`.
- `e2t.models.neuropose`: NeuroPose, the 2-D convolutional encoder-decoder.

Every network maps (N, in_channels, L) to (N, out_channels, L - left_context).
`build(name, task)` makes one by name (`NETWORKS`); `describe(model)` and
`from_description(d)` turn one into a checkpointable description and back.
"""

from __future__ import annotations

NETWORKS = {
    "tds": "emg2pose's TDS network (2.6 M parameters, left context 1,790 samples)",
    "tds-small": "the TDS design at 25 k parameters, for CPU trials and tests",
    "neuropose": "NeuroPose as emg2pose configures it (6.4 M parameters, no context lost)",
    "neuropose-small": "the NeuroPose design at ~10 k parameters, for CPU trials and tests",
}


def count_parameters(model) -> int:
    return sum(p.numel() for p in model.parameters())


def build(name: str, task):
    """A network for `task` (an `e2t.tasks.Task`) by name (see `NETWORKS`)."""
    if name in ("tds", "tds-small"):
        from e2t.models.tds import Regressor, TdsConfig

        cfg = TdsConfig.emg2pose() if name == "tds" else TdsConfig.small()
        return Regressor(task.in_channels, task.out_channels, cfg, bounded=task.bounded)
    if name in ("neuropose", "neuropose-small"):
        from e2t.models.neuropose import NeuroPose, NeuroPoseConfig

        cfg = NeuroPoseConfig.emg2pose() if name == "neuropose" else NeuroPoseConfig.small()
        return NeuroPose(task.in_channels, task.out_channels, cfg, bounded=task.bounded)
    raise ValueError(f"unknown network {name!r}; networks: {', '.join(NETWORKS)}")


def describe(model) -> dict:
    from e2t.models.neuropose import NeuroPose

    family = "neuropose" if isinstance(model, NeuroPose) else "tds"
    cfg = model.config if family == "neuropose" else model.net.config
    return {"family": family, "config": cfg.to_dict(), "in_channels": model.in_channels, "out_channels": model.out_channels, "bounded": model.bounded}


def from_description(d: dict):
    if d["family"] == "neuropose":
        from e2t.models.neuropose import NeuroPose, NeuroPoseConfig

        return NeuroPose(d["in_channels"], d["out_channels"], NeuroPoseConfig.from_dict(d["config"]), bounded=d["bounded"])
    if d["family"] == "tds":
        from e2t.models.tds import Regressor, TdsConfig

        return Regressor(d["in_channels"], d["out_channels"], TdsConfig.from_dict(d["config"]), bounded=d["bounded"])
    raise ValueError(f"unknown network family {d['family']!r}")
