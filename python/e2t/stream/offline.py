"""The offline outputs the streaming decoder reproduces (`offline_outputs`): the model
run on a whole input, its outputs at the samples the decoder gives them; and the
frames (or rollout steps) before they are brought to 2 kHz (`offline_frames`), which
the decoder's hold mode shows."""

from __future__ import annotations

import numpy as np
import torch

from e2t.errors import StreamError
from e2t.stream.steps import network_frames, no_stream_reason


def _last_aligned(m: int, period: int) -> int:
    """The last output sample (from the first) that frames 0 .. m - 1, one `period`
    apart and brought to the samples as emg2pose's `align_predictions` does
    (`e2t.stream.decoder.aligned`), give without holding the last: its coordinate
    (j + 0.5) / period - 0.5 at most m - 1."""
    return period * (m - 1) + (period - 1) // 2


def offline_outputs(model, x, every: int = 4, initial_pose=None) -> tuple[np.ndarray, np.ndarray]:
    """The offline model's outputs on a whole input x (n, in_channels) at samples
    left + j*every: (index (k,), values (k, out_channels)). Frame networks (TDS read-out,
    SensingDynamics) are run as they are (`model(x)`) on the longest window of
    left + stride*m samples, on which their interpolation (emg2pose's `align_predictions`)
    puts frame k at sample left + k*stride + (stride - 1) / 2; the outputs after the last
    frame's (which hold it there, and which a longer input would change) are left out,
    as are those after the input's last sample.
    A `StatefulPose` is rolled out by its own modules on the fixed grid of one step
    every R = sample_hz / rollout_hz samples from its first output sample, and its steps
    brought to the samples as its `forward` does (on a window of R samples a step: step
    i at sample left + i*R + (R - 1) / 2); its `forward` spreads round(n / R) steps over
    the n samples of a window instead, a grid that depends on the window's length and
    so cannot be streamed (the two meet where the window is an odd number of TDS
    strides of 80 samples, 40 x (2m + 1) outputs, and at every window's first output);
    its TDS features are the offline network's on the whole input. A `Chain`: the
    second network's offline outputs on the first's."""
    from e2t.models import align_predictions
    from e2t.models.tds import Regressor
    from e2t.models.vemg2pose import StatefulPose

    x = np.asarray(x, np.float32)
    if type(model).__name__ == "Chain":
        i1, mid = offline_outputs(model.first, x, 1)
        i2, v2 = offline_outputs(model.second, mid, every, initial_pose)
        return i2 + i1[0], v2
    left = int(model.left_context)
    first = -(-left // every) * every - left
    with torch.inference_mode():
        if isinstance(model, StatefulPose):
            _, steps = offline_frames(model, x, initial_pose)
            R = int(round(model.config.sample_hz / model.config.rollout_hz))
            y = align_predictions(torch.from_numpy(steps.T)[None], len(steps) * R)[0].numpy().T
            j = np.arange(first, min(_last_aligned(len(steps), R), x.shape[0] - 1 - left) + 1, every)  # and within the input
            return left + j, y[j]
        if not isinstance(model, Regressor) and type(model).__name__ != "SensingDynamics":
            raise StreamError(no_stream_reason(model))
        S = int(model.net.stride if isinstance(model, Regressor) else model.stride)
        m = (x.shape[0] - left) // S
        if m < 1:
            raise StreamError(f"{x.shape[0]} samples: the offline outputs need at least left context + stride = {left + S}")
        L = left + S * m
        y = model(torch.from_numpy(np.ascontiguousarray(x[:L].T))[None])[0].numpy().T  # (S*m, out)
    j = np.arange(first, _last_aligned(m, S) + 1, every)
    return left + j, y[j]


def offline_frames(model, x, initial_pose=None) -> tuple[np.ndarray, np.ndarray]:
    """The frames of a frame network (TDS read-out, SensingDynamics; through its sigmoid
    when bounded) on a whole input x (n, in_channels), or a `StatefulPose`'s rollout
    steps on its fixed grid (see `offline_outputs`), before they are brought to 2 kHz:
    (the input sample each stands for (k,): frame k's last sample left + k*stride, step
    i's left + i*R; values (k, out_channels))."""
    from e2t.models.vemg2pose import StatefulPose

    x = np.asarray(x, np.float32)
    left = int(model.left_context)
    xt = torch.from_numpy(np.ascontiguousarray(x.T))[None]
    with torch.inference_mode():
        if not isinstance(model, StatefulPose):
            y = network_frames(model, xt)[0]
            y = torch.sigmoid(y) if model.bounded else y
            S = int(getattr(model, "stride", None) or model.net.stride)
            return left + S * np.arange(y.shape[-1]), y.numpy().T
        return _rollout_steps(model, xt, initial_pose)


def _rollout_steps(model, xt, initial_pose):
    cfg = model.config
    left, S = int(model.left_context), int(model.net.stride)
    R = int(round(cfg.sample_hz / cfg.rollout_hz))
    feats = model.net(xt)[0]  # (features, F)
    F_ = feats.shape[-1]
    steps = (F_ - 1) * S // R + 1  # the steps whose features lie within the frames
    if steps < 2:
        raise StreamError("the input is too short for two rollout steps")
    coord = torch.arange(steps, dtype=torch.float64) * R / S
    k0 = coord.floor().long().clamp(max=F_ - 1)
    k1 = (k0 + 1).clamp(max=F_ - 1)
    w = (coord - k0).to(feats.dtype)
    g = feats[:, k0] * (1 - w) + feats[:, k1] * w  # (features, steps)
    if cfg.provide_initial_pose:
        if initial_pose is None:
            raise StreamError("this model starts from the true initial pose: pass initial_pose")
        state = torch.as_tensor(np.asarray(initial_pose, np.float32)).reshape(1, -1)
    else:
        state = torch.zeros(1, model.out_channels)
    hidden, preds = None, []
    for t in range(steps):
        inputs = torch.cat([g[:, t][None], state], dim=-1) if cfg.state_condition else g[:, t][None]
        o, hidden = model.decode_step(inputs, hidden)
        state = model.next_state(o, state, t)
        preds.append(state[0])
    return left + R * np.arange(steps), torch.stack(preds).numpy()  # (steps, out): step i at sample left + i*R


__all__ = ["offline_frames", "offline_outputs"]
