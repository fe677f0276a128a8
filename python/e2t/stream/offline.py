"""The offline outputs the streaming decoder reproduces (`offline_outputs`): the model
run on a whole input, its outputs at the samples the decoder gives them."""

from __future__ import annotations

import numpy as np
import torch

from e2t.errors import StreamError
from e2t.stream.steps import no_stream_reason


def offline_outputs(model, x, every: int = 4, initial_pose=None) -> tuple[np.ndarray, np.ndarray]:
    """The offline model's outputs on a whole input x (n, in_channels) at samples
    left + j*every: (index (k,), values (k, out_channels)). Frame networks (TDS read-out,
    SensingDynamics) are run as they are (`model(x)`) on the longest window of
    left + stride*m + 1 samples, on which their interpolation puts frame k at sample
    left + k*stride. A `StatefulPose` is rolled out by its own modules on the fixed grid
    of one step every sample_hz / rollout_hz samples from its first output sample (its
    `forward` spreads round(n / 40) steps over the n samples of a window instead, a
    grid that depends on the window's length and so cannot be streamed); its TDS
    features are the offline network's on the whole input. A `Chain`: the second
    network's offline outputs on the first's."""
    from e2t.models.tds import Regressor
    from e2t.models.vemg2pose import StatefulPose

    x = np.asarray(x, np.float32)
    if type(model).__name__ == "Chain":
        i1, mid = offline_outputs(model.first, x, 1)
        i2, v2 = offline_outputs(model.second, mid, every, initial_pose)
        return i2 + i1[0], v2
    left = int(model.left_context)
    with torch.inference_mode():
        if isinstance(model, StatefulPose):
            return _offline_rollout(model, x, every, initial_pose)
        if not isinstance(model, Regressor) and type(model).__name__ != "SensingDynamics":
            raise StreamError(no_stream_reason(model))
        S = int(model.net.stride if isinstance(model, Regressor) else model.stride)
        m = (x.shape[0] - left - 1) // S
        if m < 1:
            raise StreamError(f"{x.shape[0]} samples: the offline outputs need at least left context + 1 + stride = {left + 1 + S}")
        L = left + S * m + 1
        y = model(torch.from_numpy(np.ascontiguousarray(x[:L].T))[None])[0].numpy().T  # (S*m + 1, out)
    j = np.arange(-(-left // every) * every, L, every) - left
    return left + j, y[j]


def _offline_rollout(model, x, every, initial_pose):
    cfg = model.config
    left, S = int(model.left_context), int(model.net.stride)
    R = int(round(cfg.sample_hz / cfg.rollout_hz))
    feats = model.net(torch.from_numpy(np.ascontiguousarray(x.T))[None])[0]  # (features, F)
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
    y = torch.stack(preds, dim=-1)[None]  # (1, out, steps): step i at sample i*R
    n = (steps - 1) * R + 1
    y = torch.nn.functional.interpolate(y, size=n, mode="linear", align_corners=True)[0].numpy().T
    j = np.arange(-(-left // every) * every, left + n, every) - left
    return left + j, y[j]


__all__ = ["offline_outputs"]
