"""`e2t export --quantize int8`: onnxruntime's dynamic int8 quantization of an exported
streaming graph (an explicit option: not the float32 model, not the default).

Every matrix product with constant weights (`MatMul`, and `Gemm` rewritten as `MatMul`
+ `Add` first; the weights made its second operand where they are its first,
`weights_right`) gets 8-bit weights, `WEIGHT_TYPE` with a scale and zero point per output
column (`PER_CHANNEL`), and its input quantized to uint8 at run time from its own range
per call (`onnxruntime.quantization.quantize_dynamic`). Unsigned weights: on a CPU
without VNNI (AVX2, as the project's machine) onnxruntime multiplies uint8 inputs by
signed int8 weights with VPMADDUBSW, whose 16-bit sums saturate; the full TDS's
outputs on a real session differed from float32 by 3x more RMS with signed weights
than with unsigned ones (0.018 against 0.0057, measured with `bench/bench_stream.py
--int8-error`'s method), at the same speed. A TDS's convolutions are exported
as such products (`e2t.stream.steps.TdsStep`, time-major; onnxruntime's integer
convolution would run slower than its float one), so all of its weights are 8-bit;
the layer norms and the LSTM stay float32. The full TDS emg2tendon's file is 3.1 MB
instead of 11.9 MB. The error this costs is measured
against the float32 model (`bench/bench_stream.py`, docs/stream.md) and bounded in the
tests.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
from pathlib import Path

from e2t.stream.onnx_step import need

WEIGHT_TYPE = "QUInt8"  # onnxruntime.quantization.QuantType's name: uint8 weights (see above)
PER_CHANNEL = True


def _transposed(g, inits: dict, name: str) -> str:
    """The name of initializer `name`'s transpose, added once per weight (a folded
    graph's decoder steps share theirs)."""
    from onnx import numpy_helper

    t = f"{name}_t"
    if t not in inits:
        inits[t] = numpy_helper.from_array(numpy_helper.to_array(inits[name]).T.copy(), t)
        g.initializer.append(inits[t])
    return t


def _set_nodes(g, nodes: list) -> None:
    """The graph's nodes replaced by `nodes`, the initializers they no longer use dropped."""
    del g.node[:]
    g.node.extend(nodes)
    used = {i for n in g.node for i in n.input}
    keep = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(keep)


def gemm_to_matmul(model):
    """Each `Gemm` (alpha = beta = 1, A not transposed, B a constant) rewritten as
    `MatMul` (B transposed where `transB`) + `Add` of its bias: what the dynamic
    quantizer quantizes. In place; returns the model."""
    onnx = need("onnx", "quantizing an ONNX step")
    from onnx import helper

    g = model.graph
    inits = {i.name: i for i in g.initializer}
    nodes = []
    for n in g.node:
        at = {a.name: helper.get_attribute_value(a) for a in n.attribute} if n.op_type == "Gemm" else {}
        if n.op_type != "Gemm" or n.input[1] not in inits or at.get("alpha", 1.0) != 1.0 or at.get("beta", 1.0) != 1.0 or at.get("transA", 0):
            nodes.append(n)
            continue
        bname = _transposed(g, inits, n.input[1]) if at.get("transB", 0) else n.input[1]
        bias = len(n.input) > 2 and n.input[2] != ""
        mm = f"{n.output[0]}_matmul" if bias else n.output[0]
        nodes.append(helper.make_node("MatMul", [n.input[0], bname], [mm], name=f"{n.name}_matmul"))
        if bias:
            nodes.append(helper.make_node("Add", [mm, n.input[2]], [n.output[0]], name=f"{n.name}_bias"))
    _set_nodes(g, nodes)
    onnx.checker.check_model(model)
    return model


def weights_right(model):
    """Each product whose constant weights are its first operand (`MatMul(W, X)`, W
    2-D; `Gemm(W, X, C)`: a time-major TDS block's convolution, weights times a
    window's rows) rewritten with them second, `Transpose(MatMul(Transpose(X), W^T))`
    (+ `Add` of C): the dynamic quantizer quantizes a product's second operand as its
    weights (per output column: per output channel here) and its first as the
    activation. In place; returns the model."""
    onnx = need("onnx", "quantizing an ONNX step")
    from onnx import helper

    g = onnx.shape_inference.infer_shapes(model).graph
    rank = {v.name: len(v.type.tensor_type.shape.dim) for v in [*g.value_info, *g.input, *g.output]}
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    nodes = []
    for n in g.node:
        at = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        w, x = n.input[0], n.input[1] if len(n.input) > 1 else ""
        ok = n.op_type in ("MatMul", "Gemm") and w in inits and x not in inits and len(inits[w].dims) == 2 and rank.get(x, 0) >= 2
        if n.op_type == "Gemm":
            ok = ok and at.get("alpha", 1.0) == 1.0 and at.get("beta", 1.0) == 1.0 and not at.get("transA", 0) and not at.get("transB", 0)
        if not ok:
            nodes.append(n)
            continue
        wt = _transposed(g, inits, w)
        r = rank[x]
        perm = [*range(r - 2), r - 1, r - 2]
        bias = n.op_type == "Gemm" and len(n.input) > 2 and n.input[2] != ""
        out = f"{n.output[0]}_t" if bias else n.output[0]
        nodes += [
            helper.make_node("Transpose", [x], [f"{n.name}_xt"], name=f"{n.name}_xt", perm=perm),
            helper.make_node("MatMul", [f"{n.name}_xt", wt], [f"{n.name}_mm"], name=f"{n.name}_matmul"),
            helper.make_node("Transpose", [f"{n.name}_mm"], [out], name=f"{n.name}_t", perm=perm),
        ]
        if bias:
            nodes.append(helper.make_node("Add", [out, n.input[2]], [n.output[0]], name=f"{n.name}_bias"))
    _set_nodes(g, nodes)
    return model


@contextlib.contextmanager
def _quiet():
    """onnxruntime's quantizer logs a warning advising its pre-processing (shape
    inference for graphs it cannot follow: ours are plain)."""
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


def quantize_int8(model):
    """An exported step (ModelProto) -> its dynamic int8 quantization (ModelProto)."""
    onnx = need("onnx", "quantizing an ONNX step")
    q = need("onnxruntime.quantization", "quantizing an ONNX step (e2t export --quantize int8)")
    model = gemm_to_matmul(weights_right(model))
    with tempfile.TemporaryDirectory(prefix="e2t-quantize-") as d, _quiet():
        src, dst = Path(d) / "f32.onnx", Path(d) / "int8.onnx"
        onnx.save(model, str(src))
        q.quantize_dynamic(str(src), str(dst), op_types_to_quantize=["MatMul"], weight_type=getattr(q.QuantType, WEIGHT_TYPE), per_channel=PER_CHANNEL)
        return onnx.load(str(dst))


__all__ = ["PER_CHANNEL", "WEIGHT_TYPE", "gemm_to_matmul", "quantize_int8", "weights_right"]
