"""emg2pose's stateful pose decoders: TDS features read by a decoder (an LSTM,
"vemg2pose", or an MLP, emg2pose's `regression_emg2pose`, e2t's "tds") that also sees
its own previous output, rolled out step by step.

Written from emg2pose's description and configuration (`config/experiment/
tracking_vemg2pose.yaml`, `config/pose_module/decoder/lstm.yaml`,
`vemg_with_initial_state.yaml`): the TDS network's 64 features are resampled to the
rollout rate (50 steps a second); at each step a 2-layer LSTM of 512 units reads the
features and the previous pose (84 inputs), a leaky ReLU and a linear layer give its
output, scaled by 0.01. In the tracking configuration (`vemg2pose`, emg2pose's best
model) the rollout starts from the true pose at the first predicted sample (given
to the model: `needs_initial_pose`) and the output is a velocity added to the previous
pose. In the regression configuration (`vemg2pose-regression`,
`VEMG2PoseWithInitialState`) the rollout starts from zeros and the decoder gives a
position and a velocity: the position for the first `num_position_steps` samples (500,
250 ms), the previous pose plus the velocity after. The rolled-out poses are
interpolated linearly back onto every target sample as emg2pose's `align_predictions`
does (`e2t.models.align_predictions`: torch's linear interpolation without aligned
corners, step i at sample (i + 0.5) * 40 - 0.5 of a window of 40 samples a step); the
features are resampled to the steps with aligned corners, as emg2pose's are.

The MLP decoder (`config/pose_module/decoder/mlp.yaml`, `pose_stateful.yaml`): the
features and the previous output (84 inputs for poses) through Linear 512, LayerNorm,
LeakyReLU, Linear 512, LayerNorm, LeakyReLU, Linear 20, scaled by 0.01; with
`predict_vel` False (`regression_emg2pose`, `tracking_emg2pose`) its output is the
pose itself. For muscle controls (`bounded`, the emg2tendon task, which emg2pose does
not have) the decoder's output goes through a sigmoid instead of the 0.01 scale, and
the previous controls are its state.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn
from torch.nn import functional as F

from e2t.models import MeanStart, align_predictions
from e2t.models.tds import TdsConfig, TdsNetwork


@dataclasses.dataclass(frozen=True)
class StatefulConfig:
    tds: TdsConfig
    hidden: int = 512
    layers: int = 2
    scale: float = 0.01
    rollout_hz: float = 50.0
    sample_hz: float = 2000.0
    predict_vel: bool = True
    provide_initial_pose: bool = True
    num_position_steps: int = 0  # samples (at sample_hz) predicted as positions before velocities; 0: velocity throughout
    decoder: str = "lstm"  # "lstm" (SequentialLSTM) or "mlp" (emg2pose's MLP decoder)
    mlp: tuple[int, ...] = (512, 512)  # the MLP decoder's hidden layers
    layer_norm: bool = True  # in the MLP decoder
    state_condition: bool = True  # the previous output is a decoder input

    @staticmethod
    def tracking() -> StatefulConfig:
        """emg2pose's `tracking_vemg2pose`: initial pose given, velocity predicted."""
        return StatefulConfig(tds=TdsConfig.emg2pose())

    @staticmethod
    def regression() -> StatefulConfig:
        """emg2pose's `regression_vemg2pose` (`VEMG2PoseWithInitialState`)."""
        return StatefulConfig(tds=TdsConfig.emg2pose(), provide_initial_pose=False, num_position_steps=500)

    @staticmethod
    def small() -> StatefulConfig:
        return StatefulConfig(tds=TdsConfig.small(), hidden=32, layers=1)

    @staticmethod
    def regression_small() -> StatefulConfig:
        """`regression_vemg2pose` at CPU size: the small TDS and one LSTM layer of 64 units
        (best sEMG -> pose val_loss in 353 s on one core: 0.2964, against 0.2989 with 32
        units; docs/notes/cpu-preset.md)."""
        return dataclasses.replace(StatefulConfig.regression(), tds=TdsConfig.small(), hidden=64, layers=1)

    @staticmethod
    def emg2pose_regression() -> StatefulConfig:
        """emg2pose's `regression_emg2pose`: TDS + the MLP decoder fed its previous pose
        (`state_condition`), positions (`predict_vel` False), no initial pose."""
        return StatefulConfig(tds=TdsConfig.emg2pose(), decoder="mlp", predict_vel=False, provide_initial_pose=False)

    @staticmethod
    def emg2pose_tracking() -> StatefulConfig:
        """emg2pose's `tracking_emg2pose`: as `regression_emg2pose`, started from the true pose."""
        return dataclasses.replace(StatefulConfig.emg2pose_regression(), provide_initial_pose=True)

    @staticmethod
    def emg2pose_regression_small() -> StatefulConfig:
        return dataclasses.replace(StatefulConfig.emg2pose_regression(), tds=TdsConfig.small(), mlp=(64, 64))

    @staticmethod
    def emg2pose_tracking_small() -> StatefulConfig:
        return dataclasses.replace(StatefulConfig.emg2pose_regression_small(), provide_initial_pose=True)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["tds"] = self.tds.to_dict()
        return d

    @staticmethod
    def from_dict(d: dict) -> StatefulConfig:
        d = dict(d)
        d["tds"] = TdsConfig.from_dict(d["tds"])
        if "mlp" in d:
            d["mlp"] = tuple(int(h) for h in d["mlp"])
        return StatefulConfig(**d)


class StatefulPose(MeanStart, nn.Module):
    """(N, in_channels, L) [+ the initial pose (N, out_channels)] -> (N, out_channels,
    L - left_context)."""

    def __init__(self, in_channels: int, out_channels: int, config: StatefulConfig | None = None, bounded: bool = False):
        super().__init__()
        cfg = config or StatefulConfig.tracking()
        if cfg.decoder not in ("lstm", "mlp"):
            raise ValueError(f"decoder must be 'lstm' or 'mlp', got {cfg.decoder!r}")
        if bounded and (cfg.decoder != "mlp" or cfg.predict_vel or cfg.provide_initial_pose or cfg.num_position_steps):
            raise ValueError("vemg2pose predicts poses (tasks emg2pose, tendon2pose), not bounded muscle controls")
        self.config, self.in_channels, self.out_channels, self.bounded = cfg, in_channels, out_channels, bool(bounded)
        self.net = TdsNetwork(in_channels, cfg.tds)
        n_in = self.net.out_features + (out_channels if cfg.state_condition else 0)
        n_out = out_channels * (2 if cfg.num_position_steps else 1)
        if cfg.decoder == "lstm":
            self.lstm = nn.LSTM(n_in, cfg.hidden, cfg.layers, batch_first=True)
            self.head = nn.Sequential(nn.LeakyReLU(), nn.Linear(cfg.hidden, n_out))
        else:
            layers: list[nn.Module] = []
            sizes = (n_in, *cfg.mlp)
            for a, b in zip(sizes[:-1], sizes[1:]):
                layers += [nn.Linear(a, b), *([nn.LayerNorm(b)] if cfg.layer_norm else []), nn.LeakyReLU()]
            self.head = nn.Sequential(*layers, nn.Linear(sizes[-1], n_out))
        self.left_context = self.net.left_context
        self.needs_initial_pose = cfg.provide_initial_pose

    @property
    def position_scale(self) -> float | None:
        """The 0.01 on the decoder's positions (None: it predicts bounded controls, or
        velocities only). With that scale Adam moves an output by about lr x 0.01 a
        step, so from PyTorch's initialisation the decoder spends thousands of steps
        walking to the mean pose before its features matter; `init_output` starts it
        there (the last layer's position biases become mean / scale)."""
        cfg = self.config
        return None if self.bounded or (cfg.predict_vel and not cfg.num_position_steps) else cfg.scale

    def _output_layer(self):
        return self.head[-1]

    def decode_step(self, inputs: torch.Tensor, hidden):
        """One rollout step of the decoder: (batch, features) inputs (the step's
        features with the previous pose) and the LSTM state (None for the MLP decoder)
        -> (the head's output, the new state). The streaming decoder calls it frame by
        frame."""
        if self.config.decoder == "lstm":
            out, hidden = self.lstm(inputs[:, None], hidden)
            return self.head(out[:, 0]), hidden
        return self.head(inputs), None

    @property
    def position_steps(self) -> int:
        """Rollout steps that predict positions before velocities take over."""
        cfg = self.config
        return round(cfg.num_position_steps * cfg.rollout_hz / cfg.sample_hz)

    def next_state(self, o: torch.Tensor, state: torch.Tensor, t: int) -> torch.Tensor:
        """The decoder's state after its output `o` at rollout step `t` (the forward
        pass and the streaming decoder step through this one rule)."""
        cfg = self.config
        if self.bounded:  # muscle controls: a sigmoid instead of the scale
            return torch.sigmoid(o)
        o = o * cfg.scale
        if cfg.num_position_steps:
            pos, vel = o.split(self.out_channels, dim=-1)
            return pos if t < self.position_steps else state + vel
        return state + o if cfg.predict_vel else o

    def forward(self, x: torch.Tensor, initial: torch.Tensor | None = None) -> torch.Tensor:
        cfg = self.config
        n, _, length = x.shape
        n_out = length - self.left_context
        if n_out < 1:
            raise ValueError(f"input of {length} samples: the network needs more than its left context of {self.left_context}")
        if cfg.provide_initial_pose:
            if initial is None:
                raise ValueError("this vemg2pose model starts from the true initial pose: pass `initial` (N, out_channels)")
            state = initial.to(x.dtype)
        else:
            state = x.new_zeros(n, self.out_channels)
        feats = self.net(x)
        steps = max(1, round(n_out / cfg.sample_hz * cfg.rollout_hz))
        feats = F.interpolate(feats, size=steps, mode="linear", align_corners=True) if feats.shape[-1] > 1 else feats.expand(-1, -1, steps)
        hidden = None
        preds = []
        for t in range(steps):
            inputs = torch.cat([feats[:, :, t], state], dim=-1) if cfg.state_condition else feats[:, :, t]
            o, hidden = self.decode_step(inputs, hidden)
            state = self.next_state(o, state, t)
            preds.append(state)
        y = torch.stack(preds, dim=-1)
        return align_predictions(y, n_out)


__all__ = ["StatefulConfig", "StatefulPose"]
