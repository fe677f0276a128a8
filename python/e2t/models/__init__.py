"""The paper's networks (PyTorch; imported only when used).

- `e2t.models.tds`: the Time-Depth Separable convolutional network (emg2pose's TDS) and
  a stateless linear `Regressor` on it ("tds-linear").
- `e2t.models.neuropose`: NeuroPose, the 2-D convolutional encoder-decoder.
- `e2t.models.sensingdynamics`: SensingDynamics, 3-D convolutions over the electrode
  ring and time.
- `e2t.models.vemg2pose`: emg2pose's stateful decoders on TDS features, fed their
  previous output: the MLP of `regression_emg2pose` ("tds", every task) and the LSTM of
  `regression_vemg2pose` / `tracking_vemg2pose` ("vemg2pose-regression", "vemg2pose",
  pose tasks). `EMG2POSE_CONFIG` names the emg2pose experiment of each network.
- `e2t.models.cldm` (when present): the conditional latent diffusion model; names
  starting with ``cldm`` and descriptions of family ``cldm`` are handed to it.

Every network maps (N, in_channels, L) to (N, out_channels, L - left_context); one
with `needs_initial_pose` also takes the true pose at its first output sample.
`build(name, task)` makes one by name (`NETWORKS`); `describe(model)` and
`from_description(d)` turn one into a checkpointable description and back.
"""

from __future__ import annotations

import importlib.util

import numpy as np

NETWORKS = {
    "tds": "emg2pose's regression_emg2pose: TDS features (1,790 samples of left context), an MLP decoder fed its previous output, no initial pose (3.0 M parameters)",
    "tds-small": "the regression_emg2pose design with the small TDS (750 samples of left context, batch norm in its strided convolutions) and a 64-unit MLP decoder, for CPU trials and tests",
    "tds-tracking": "emg2pose's tracking_emg2pose: regression_emg2pose started from the true pose (pose tasks; given the initial pose)",
    "tds-tracking-small": "tracking_emg2pose with the small TDS (pose tasks; given the initial pose)",
    "tds-linear": "the TDS network with a stateless linear read-out (not one of emg2pose's experiments)",
    "tds-linear-small": "the stateless read-out of the small TDS (27 k parameters on emg2tendon)",
    "neuropose": "NeuroPose as emg2pose's regression_neuropose configures it (6.4 M parameters, no context lost)",
    "neuropose-small": "the NeuroPose design with a quarter of emg2pose's widths (~80 k parameters), for CPU trials and tests",
    "sensingdynamics": "SensingDynamics' 3-D convolutions on the 16-electrode ring (left context 1,790 samples, as TDS)",
    "sensingdynamics-small": "the SensingDynamics design at a few thousand parameters (left context 622 samples), for CPU trials and tests",
    "vemg2pose": "emg2pose's tracking_vemg2pose: TDS features, a 2x512 LSTM fed its previous pose, velocity from the true initial pose (pose tasks; given the initial pose)",
    "vemg2pose-small": "tracking_vemg2pose with the small TDS and a 32-unit LSTM (pose tasks; given the initial pose)",
    "vemg2pose-regression": "emg2pose's regression_vemg2pose (its best regression model): no initial pose, positions for 250 ms then velocities (pose tasks)",
    "vemg2pose-regression-small": "regression_vemg2pose with the small TDS and a 64-unit LSTM (pose tasks)",
}

EMG2POSE_CONFIG = {
    "tds": "regression_emg2pose",
    "tds-tracking": "tracking_emg2pose",
    "neuropose": "regression_neuropose",
    "vemg2pose": "tracking_vemg2pose",
    "vemg2pose-regression": "regression_vemg2pose",
}
"""The emg2pose experiment (`config/experiment/<name>.yaml`) each network reproduces
(small variants: the same design at CPU size); SensingDynamics and the stateless TDS
read-out are not emg2pose's."""

POSE_ONLY = ("vemg2pose",)  # families that predict poses only


def cldm_available() -> bool:
    """Whether the conditional latent diffusion model (`e2t.models.cldm`) and what it
    needs (torch, diffusers) are installed; nothing is imported to tell."""
    try:
        return all(importlib.util.find_spec(m) is not None for m in ("e2t.models.cldm", "torch", "diffusers"))
    except (ImportError, ValueError):
        return False


def network_names() -> dict[str, str]:
    """`NETWORKS`, plus the CLDM's names when `e2t.models.cldm` is present."""
    out = dict(NETWORKS)
    if cldm_available():
        try:
            from e2t.models import cldm
        except ImportError:  # a broken torch or diffusers: the baselines still work
            return out
        out.update(getattr(cldm, "NETWORKS", {"cldm": "the conditional latent diffusion model", "cldm-small": "the CLDM at test size"}))
    return out


def family(name: str) -> str:
    """The family of a network name: tds, neuropose, sensingdynamics, vemg2pose, cldm."""
    return name.split("-")[0]


def emg2pose_config(name: str) -> str | None:
    """The emg2pose experiment a network name reproduces (None: not one of emg2pose's)."""
    return EMG2POSE_CONFIG.get(name.removesuffix("-small"))


def needs_initial_pose(name: str) -> bool:
    """Whether a network is one of the tracking variants, given the true initial pose."""
    return name.removesuffix("-small") in ("tds-tracking", "vemg2pose")


def suits(name: str, task) -> bool:
    """Whether network `name` can be trained for `task` (pose-only families need a
    pose target)."""
    return not ((family(name) in POSE_ONLY or needs_initial_pose(name)) and task.bounded)


def count_parameters(model) -> int:
    """The number of parameters of a torch module."""
    return sum(p.numel() for p in model.parameters())


MEAN_CLIP = 1e-3
"""A bounded output starts at its mean clipped to [MEAN_CLIP, 1 - MEAN_CLIP] (a control
that is always 0 would need an infinite logit)."""


class MeanStart:
    """A network whose outputs can start at a given per-channel mean (`e2t.learn.fit`'s
    `output_init="mean"`): the bias of the layer that gives the outputs is set so that,
    with that layer's weights at zero, the network would output the mean. Bounded
    networks (controls, through a sigmoid): the bias is the logit of the mean (clipped by
    MEAN_CLIP); a decoder that scales its positions (`position_scale`): mean / scale.
    Subclasses name the layer (`_output_layer`)."""

    bounded: bool = False  # set by every subclass: outputs through a sigmoid (controls)
    position_scale: float | None = None  # the factor on an unbounded network's positions; None: they do not start at a mean

    def _output_layer(self):
        raise NotImplementedError

    @property
    def starts_at_mean(self) -> bool:
        """Whether `init_output` applies to this network."""
        return bool(self.bounded) or self.position_scale is not None

    def init_output(self, mean) -> None:
        """Start the outputs at `mean` (one value per output channel)."""
        import torch

        if not self.starts_at_mean:
            raise ValueError(f"{type(self).__name__} here has unbounded, unscaled outputs (or velocities only): it has no positions to start at a mean")
        m = np.asarray(mean, dtype=np.float64).reshape(-1)
        n = int(self.out_channels)
        if m.size != n:
            raise ValueError(f"a mean of {m.size} values for a network of {n} outputs")
        if self.bounded:
            p = np.clip(m, MEAN_CLIP, 1.0 - MEAN_CLIP)
            bias = np.log(p / (1.0 - p))
        else:
            bias = m / float(self.position_scale)
        layer = self._output_layer()
        with torch.no_grad():
            layer.bias[:n] = torch.as_tensor(bias, dtype=layer.bias.dtype)


def align_predictions(y, n: int):
    """emg2pose's `align_predictions` (its `pose_modules.py`): a network's frames (N, C,
    F) stretched onto the n target samples by torch's linear interpolation without
    aligned corners: frame k lands at sample (k + 0.5) n / F - 0.5, the samples before
    the first frame's and after the last's hold them. Every e2t network that gives
    fewer outputs than target samples (TDS read-out, SensingDynamics, the stateful
    decoders' rollouts, NeuroPose on a window its pooling does not divide) brings them
    to 2 kHz so."""
    from torch.nn import functional as F

    return y if y.shape[-1] == n else F.interpolate(y, size=n, mode="linear", align_corners=False)


def build(name: str, task):
    """A network for `task` (an `e2t.learn.tasks.Task`) by name (see `network_names()`)."""
    if name.startswith("cldm"):
        if not cldm_available():
            raise ValueError(f"network {name!r} needs e2t.models.cldm, which is not installed")
        from e2t.models import cldm

        return cldm.build(name, task)
    if name in ("tds-linear", "tds-linear-small"):
        from e2t.models.tds import Regressor, TdsConfig

        cfg = TdsConfig.emg2pose() if name == "tds-linear" else TdsConfig.small()
        return Regressor(task.in_channels, task.out_channels, cfg, bounded=task.bounded)
    if name in ("neuropose", "neuropose-small"):
        from e2t.models.neuropose import NeuroPose, NeuroPoseConfig

        cfg = NeuroPoseConfig.emg2pose() if name == "neuropose" else NeuroPoseConfig.small()
        return NeuroPose(task.in_channels, task.out_channels, cfg, bounded=task.bounded)
    if name in ("sensingdynamics", "sensingdynamics-small"):
        from e2t.models.sensingdynamics import SensingDynamics, SensingDynamicsConfig

        cfg = SensingDynamicsConfig.full() if name == "sensingdynamics" else SensingDynamicsConfig.small()
        return SensingDynamics(task.in_channels, task.out_channels, cfg, bounded=task.bounded)
    stateful = {
        "tds": "emg2pose_regression", "tds-small": "emg2pose_regression_small", "tds-tracking": "emg2pose_tracking",
        "tds-tracking-small": "emg2pose_tracking_small", "vemg2pose": "tracking", "vemg2pose-small": "small",
        "vemg2pose-regression": "regression", "vemg2pose-regression-small": "regression_small",
    }  # fmt: skip
    if name in stateful:
        from e2t.models.vemg2pose import StatefulConfig, StatefulPose

        if task.bounded and not suits(name, task):
            raise ValueError(f"{name} predicts poses: tasks emg2pose and tendon2pose, not {task.name}")
        cfg = getattr(StatefulConfig, stateful[name])()
        return StatefulPose(task.in_channels, task.out_channels, cfg, bounded=task.bounded)
    raise ValueError(f"unknown network {name!r}; networks: {', '.join(network_names())}")


def describe(model) -> dict:
    """A plain description of `model` from which `from_description` rebuilds it."""
    from e2t.models.neuropose import NeuroPose
    from e2t.models.sensingdynamics import SensingDynamics
    from e2t.models.tds import Regressor
    from e2t.models.vemg2pose import StatefulPose

    kinds = ((NeuroPose, "neuropose"), (SensingDynamics, "sensingdynamics"), (StatefulPose, "vemg2pose"), (Regressor, "tds"))
    fam = next((f for cls, f in kinds if isinstance(model, cls)), None)
    if fam is None:
        if type(model).__module__.startswith("e2t.models.cldm") or getattr(model, "family", None) == "cldm":
            from e2t.models import cldm

            d = cldm.describe(model) if hasattr(cldm, "describe") else model.describe()
            return {"family": "cldm", **{k: v for k, v in d.items() if k != "family"}}
        raise ValueError(f"not a network e2t describes: {type(model).__name__}")
    cfg = model.net.config if fam == "tds" else model.config
    return {"family": fam, "config": cfg.to_dict(), "in_channels": model.in_channels, "out_channels": model.out_channels, "bounded": model.bounded}


def from_description(d: dict):
    """The network a description (`describe`, kept in checkpoints) stands for, with fresh weights."""
    fam = d["family"]
    if fam == "cldm":
        if not cldm_available():
            raise ValueError("a CLDM checkpoint needs e2t.models.cldm, which is not installed")
        from e2t.models import cldm

        return cldm.from_description(d)
    if fam == "neuropose":
        from e2t.models.neuropose import NeuroPose, NeuroPoseConfig

        return NeuroPose(d["in_channels"], d["out_channels"], NeuroPoseConfig.from_dict(d["config"]), bounded=d["bounded"])
    if fam == "tds":
        from e2t.models.tds import Regressor, TdsConfig

        return Regressor(d["in_channels"], d["out_channels"], TdsConfig.from_dict(d["config"]), bounded=d["bounded"])
    if fam == "sensingdynamics":
        from e2t.models.sensingdynamics import SensingDynamics, SensingDynamicsConfig

        return SensingDynamics(d["in_channels"], d["out_channels"], SensingDynamicsConfig.from_dict(d["config"]), bounded=d["bounded"])
    if fam == "vemg2pose":
        from e2t.models.vemg2pose import StatefulConfig, StatefulPose

        return StatefulPose(d["in_channels"], d["out_channels"], StatefulConfig.from_dict(d["config"]), bounded=bool(d.get("bounded", False)))
    raise ValueError(f"unknown network family {fam!r}")
