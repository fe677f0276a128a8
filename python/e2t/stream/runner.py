"""Running a step over samples of any chunk length, in torch.

`TorchRunner` runs a step module a stride at a time; `StreamingTdsRunner` runs a
`TdsStep`'s ops column by column as the samples arrive (the same numbers); `FrameStream`
feeds either (or onnxruntime's `e2t.stream.onnx_step.OnnxRunner`) samples of any chunk
length and gives the frames completed. The plans of a stateful decoder's MLP and LSTM
(`mlp_plan`, `lstm_plan`, run a step at a time by `run_mlp`, `run_lstm`) are its torch
runner, as `e2t.stream.decoder`'s rollout calls them.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from e2t.errors import StreamError
from e2t.stream.steps import TdsStep, layer_norm_args


class TorchRunner:
    """Runs a step module in torch: `(x (stride, channels) float32, state) -> (frame
    (features,), state)`."""

    def __init__(self, step: nn.Module):
        self.step = step

    def initial_state(self):
        return self.step.initial_state()

    def __call__(self, x: np.ndarray, state):
        y, *state = self.step(torch.from_numpy(np.ascontiguousarray(x.T))[None], *state)
        return y[0, :, -1].numpy(), state


class _Rows:
    """Time-major rows (time, features) of one layer's input: appended at the end,
    dropped from the front, compacted (one copy) when the end reaches the capacity.
    Starts with `keep` zero rows (the layer's zero left context, as `TdsStep`'s state)."""

    def __init__(self, width: int, keep: int):
        self.width, self.keep = int(width), int(keep)
        self.buf = torch.zeros(max(64, 4 * (self.keep + 8)), self.width)
        self.lo, self.hi = 0, self.keep

    def append(self, rows: torch.Tensor) -> None:
        m, n = rows.shape[0], self.hi - self.lo
        if self.hi + m > self.buf.shape[0]:
            if 2 * (n + m) > self.buf.shape[0]:
                new = torch.empty(2 * (n + m), self.width)
                new[:n] = self.buf[self.lo : self.hi]
                self.buf = new
            else:
                self.buf[:n] = self.buf[self.lo : self.hi].clone()
            self.lo, self.hi = 0, n
        self.buf[self.hi : self.hi + m] = rows
        self.hi += m

    def windows(self, k: int, s: int) -> tuple[torch.Tensor, int]:
        """The complete windows of k rows at stride s from the front, as a (q, k*width)
        strided view (tap-major: row j is rows j*s .. j*s+k-1 end to end), and q; the
        rows no later window needs are dropped."""
        n = self.hi - self.lo
        if n < k:
            return self.buf[:0], 0
        q = (n - k) // s + 1
        u = self.buf.as_strided((q, k * self.width), (s * self.width, 1), self.lo * self.width)
        self.lo += q * s
        return u, q


PARTIAL_WEIGHTS = 1 << 19  # a strided convolution of this many weights sums the taps that are in ahead of its window's last rows


class StreamingTdsRunner:
    """A `TdsStep` computed column by column as the samples arrive: every layer keeps
    its input rows (time-major) and computes each of its output columns as soon as the
    column's window is complete, so a hop shorter than the network's stride computes
    the early layers' columns in the hop their samples arrive instead of all of a
    frame's work in the frame's hop; and a push that completes no frame sums, for
    each strided convolution of at least `partial_weights` weights, the taps of its
    next window whose rows are in (the full TDS's last two: the hop that completes a
    frame does the rest). The layers are the step's `ops` (`e2t.stream.steps`: a
    convolution one `addmm` over its windows, a strided view of its input rows, the
    weights reordered tap-major), the same numbers as the step to float rounding.
    `push(x (n, channels))` -> the frames completed (k, features), frame by frame those
    of `TdsStep` fed the same samples a stride at a time from its zero state."""

    incremental = True

    def __init__(self, step: TdsStep, partial_weights: int = PARTIAL_WEIGHTS):
        self.step, self.partial_weights = step, int(partial_weights)
        self.ops = step.ops  # built once; push walks them
        self.reset()

    def reset(self) -> None:
        self.rows = []  # per convolution its input rows, from its zero left context
        self.partial: dict[int, list] = {}
        for op in self.ops:
            if op.kind == "conv" or op.kind == "tds":
                self.rows.append(_Rows(op.c, op.k - op.s))
                if op.kind == "conv" and op.s > 1 and op.wt.numel() >= self.partial_weights:
                    self.partial[len(self.rows) - 1] = [None, 0]  # (the sum so far, the rows in it)
            else:
                self.rows.append(None)

    def _ahead(self) -> np.ndarray:
        """A push that completes no frame sums, for each large strided convolution, the
        taps of its next window whose rows are in (so that the push completing the
        frame has only the rest to do); returns no frames."""
        for j, part in self.partial.items():
            rows = self.rows[j]
            n = rows.hi - rows.lo
            if n > part[1]:
                part[0] = self.ops[j].ahead(part[0], rows.buf[rows.lo + part[1] : rows.hi].reshape(1, -1), part[1], n)
                part[1] = n
        return _NO_FRAMES

    def push(self, x: np.ndarray) -> np.ndarray:
        h = torch.from_numpy(x)
        for j, (op, rows) in enumerate(zip(self.ops, self.rows)):
            kind = op.kind
            if kind == "conv":
                rows.append(h)
                u, q = rows.windows(op.k, op.s)
                if q == 0:
                    return self._ahead()
                part = self.partial.get(j)
                if part is not None and part[0] is not None:
                    h = op.run(u, part)
                    part[0], part[1] = None, 0
                else:
                    h = op.run(u)
            elif kind == "tds":
                k = op.k
                rows.append(h)
                lo = rows.lo
                _, q = rows.windows(k, 1)
                if q == 0:
                    return self._ahead()
                f, width = op.c, op.width
                # one window as its rows lie (k*ch_in, width); more a strided view (q, k*ch_in, width)
                win = rows.buf[lo : lo + k].view(k * op.ch, width) if q == 1 else rows.buf.as_strided((q, k * op.ch, width), (f, width, 1), lo * f)
                h = op.run(win, rows.buf[lo + k - 1 : lo + k - 1 + q])
            else:
                h = op.run(h)
        return h.numpy()


_NO_FRAMES = np.zeros((0, 0), np.float32)


class FrameStream:
    """Feeds a step samples of any chunk length. Frame k stands for input sample
    `left_context + k * stride` (its last one), as the offline network's frame k does;
    frames before the left context has filled are dropped. The state starts at zeros
    and the samples before the first at zeros, which no kept frame sees. With an
    incremental runner (spread), a push that completes a frame gives it the samples up
    to that frame's last one and keeps the rest for the next push (they belong to the
    next frame: the hop that completes a frame does no more than it must)."""

    def __init__(self, step: nn.Module, runner=None, spread: bool = True):
        self.step = step
        if runner is None:
            runner = StreamingTdsRunner(step) if isinstance(step, TdsStep) else TorchRunner(step)
        self.runner = runner  # incremental: push(samples) -> frames; else (x (stride, channels), state) -> (frame, state)
        # spread=False: an incremental runner is given whole strides only (a frame's work all in the push that completes it)
        self.incremental = bool(getattr(runner, "incremental", False))
        self.spread = bool(spread) and self.incremental
        self.left, self.stride, self.channels = int(step.left_context), int(step.stride), int(step.in_channels)
        self.reset()

    def reset(self) -> None:
        e0 = self.left % self.stride
        prefix = np.zeros((self.stride - 1 - e0, self.channels), dtype=np.float32)
        self.next_end = e0  # the sample index the next frame ends at
        self.frames = 0  # kept frames so far
        self.seen = 0  # samples given to the runner (spread), from the first real one
        if self.spread:
            self.runner.reset()
            with torch.inference_mode():
                self.runner.push(prefix)  # less than a stride: no frame
            self.pending = prefix[:0]
        elif self.incremental:
            self.runner.reset()
            self.pending = prefix
        else:
            self.state = self.runner.initial_state()
            self.pending = prefix

    def push(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x (n, channels) -> (frames (k, features) float32, their frame numbers (k,))."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.channels:
            raise StreamError(f"a chunk must be (samples, {self.channels}); got {x.shape}")
        with torch.inference_mode():
            if self.spread:
                # a push that completes a frame gives the runner the samples up to the last frame's own;
                # the rest wait for the next push (no output needs them before the next frame)
                buf = np.concatenate([self.pending, x], axis=0) if len(self.pending) else x
                end = self.seen + len(buf)  # samples in, counting those pending
                last = self.next_end + (end - 1 - self.next_end) // self.stride * self.stride if end > self.next_end else -1
                cut = len(buf) if last < 0 else last + 1 - self.seen
                ys = self.runner.push(np.array(buf[:cut]) if cut < len(buf) or not (buf.flags.writeable and buf.flags.c_contiguous) else buf)
                self.pending, self.seen = np.array(buf[cut:], np.float32), self.seen + cut
            elif self.incremental:
                buf = np.concatenate([self.pending, x], axis=0) if len(self.pending) else x
                n = buf.shape[0] // self.stride
                ys = self.runner.push(np.array(buf[: n * self.stride])) if n else _NO_FRAMES
                self.pending = np.array(buf[n * self.stride :], dtype=np.float32)
            else:
                buf = np.concatenate([self.pending, x], axis=0) if len(self.pending) else x
                n = buf.shape[0] // self.stride
                if n and getattr(self.runner, "batched", False):  # the chunk's whole strides in one call
                    ys, self.state = self.runner(buf[: n * self.stride], self.state)
                else:
                    ys = []
                    for i in range(n):
                        y, self.state = self.runner(buf[i * self.stride : (i + 1) * self.stride], self.state)
                        ys.append(y)
                self.pending = np.array(buf[n * self.stride :], dtype=np.float32)
        skip = 0
        for _ in range(len(ys)):
            if self.next_end < self.left:
                skip += 1
            self.next_end += self.stride
        if skip == len(ys):
            return _NO_FRAMES, np.zeros(0, np.int64)
        outs = np.asarray(ys[skip:] if skip else ys, dtype=np.float32)
        ks = np.arange(self.frames, self.frames + len(outs), dtype=np.int64)
        self.frames += len(outs)
        return outs, ks


def mlp_plan(head: nn.Sequential) -> list:
    """The MLP decoder's layers as (op, parameters), run by `run_mlp` without the
    modules' call overhead (the same operations as `head(inputs)`)."""
    plan = []
    for layer in head:
        if isinstance(layer, nn.Linear):
            plan.append(("linear", (layer.bias.detach()[None], layer.weight.detach().t())))
        elif isinstance(layer, nn.LayerNorm):
            plan.append(("ln", layer_norm_args(layer)))
        elif isinstance(layer, nn.LeakyReLU):
            plan.append(("leaky", float(layer.negative_slope)))
        else:
            raise StreamError(f"a layer of the MLP decoder the streaming decoder does not know: {type(layer).__name__}")
    return plan


def lstm_plan(lstm: nn.LSTM) -> list:
    """The LSTM's layers as (W_ih^T, W_hh^T, b_ih + b_hh), run a step at a time by
    `run_lstm` (torch's LSTM module takes ~15x longer for one step on one core)."""
    if lstm.bidirectional or getattr(lstm, "proj_size", 0):
        raise StreamError("a bidirectional or projected LSTM does not stream")
    return [
        (getattr(lstm, f"weight_ih_l{k}").detach().t(), getattr(lstm, f"weight_hh_l{k}").detach().t(), (getattr(lstm, f"bias_ih_l{k}") + getattr(lstm, f"bias_hh_l{k}")).detach()[None])
        for k in range(lstm.num_layers)
    ]  # fmt: skip


def run_lstm(plan: list, x: torch.Tensor, hidden):
    """One LSTM step (gates i, f, g, o as torch's LSTM): x (1, in), hidden (h, c) each
    (layers, 1, hidden) or None (zeros) -> (the last layer's h (1, hidden), (h, c))."""
    if hidden is None:
        z = torch.zeros(len(plan), 1, plan[0][1].shape[0])
        hidden = (z, z)
    h0, c0 = (torch.as_tensor(np.asarray(t)) if not isinstance(t, torch.Tensor) else t for t in hidden)
    hs, cs = [], []
    for k, (wi, wh, b) in enumerate(plan):
        i, f, g, o = torch.addmm(b, x, wi).addmm_(h0[k], wh).chunk(4, 1)
        c = torch.sigmoid(f).mul_(c0[k]).add_(torch.sigmoid(i).mul_(torch.tanh(g)))
        x = torch.sigmoid(o).mul_(torch.tanh(c))
        hs.append(x)
        cs.append(c)
    return x, (torch.stack(hs), torch.stack(cs))


def run_mlp(plan: list, h: torch.Tensor) -> torch.Tensor:
    F = torch.nn.functional
    for op, p in plan:
        if op == "linear":
            h = torch.addmm(p[0], h, p[1])
        elif op == "ln":
            h = torch.layer_norm(h, *p)
        else:
            h = F.leaky_relu_(h, p)
    return h


__all__ = ["FrameStream", "PARTIAL_WEIGHTS", "StreamingTdsRunner", "TorchRunner", "lstm_plan", "mlp_plan", "run_lstm", "run_mlp"]
