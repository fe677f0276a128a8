"""Live decoding: sEMG in, muscle controls (or the pose) out, as it arrives.

- `e2t.stream.decoder`: `Decoder` (a chunk of any length in, the outputs it completes
  out, equal to the offline model's), `Output`.
- `e2t.stream.steps`: the exportable per-stride steps (`TdsStep`, whose layers' arithmetic
  serves the torch runner and the ONNX export alike; `WindowStep`, `RolloutStep`).
- `e2t.stream.runner`: the steps run over samples of any chunk length in torch
  (`StreamingTdsRunner`, `FrameStream`); `e2t.stream.offline`: `offline_outputs` (and
  `offline_frames`, what the hold mode shows).
- `e2t.stream.export`: the steps as ONNX (state in, state out: the frame step and a
  stateful decoder's step); `e2t.stream.onnx_step` runs such files in onnxruntime.
- `e2t.stream.lsl`: Lab Streaming Layer in and out, replay of a stored session, the
  stream log; `e2t stream` and `e2t export` (`e2t.cli.stream`).

See docs/stream.md. Needs PyTorch (the models extra); ONNX and LSL the stream extra.
"""

from __future__ import annotations

__all__ = ["Decoder", "Output", "StreamError", "offline_frames", "offline_outputs"]

_WHERE = {"Decoder": "decoder", "Output": "decoder", "StreamError": "decoder", "offline_frames": "offline", "offline_outputs": "offline"}


def __getattr__(name: str):
    # lazy: `e2t.cli.stream` (the command line) is imported without torch
    if name in __all__:
        import importlib

        return getattr(importlib.import_module(f"e2t.stream.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'e2t.stream' has no attribute {name!r}")
