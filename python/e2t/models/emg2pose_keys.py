"""The one map between e2t's parameter names and emg2pose's.

e2t's networks for emg2pose's experiments (`e2t.models.EMG2POSE_CONFIG`) hold the same
parameters as emg2pose's pose modules (`emg2pose.pose_modules`: `StatePoseModule`,
`VEMG2PoseWithInitialState`, `PoseModule` around `emg2pose.networks`), of the same
shapes, under other names. `key_pairs(model)` lists them, one (e2t name, emg2pose name)
pair per entry of `model.state_dict()`; the names of emg2pose's Lightning module
(`Emg2PoseModule`, what its checkpoints hold) are the pose module's behind
`LIGHTNING_PREFIX`. The parity tests load e2t's weights into emg2pose's modules
through it (`to_emg2pose`), and `e2t import-emg2pose` loads emg2pose's checkpoints
into e2t's networks through it (`from_emg2pose`).

The map, module by module (i: e2t's index in `net.layers`, a flat list; emg2pose nests
its TDS stages):

=====================================================  ====================================================================
e2t (`StatefulPose`)                                   emg2pose (`StatePoseModule`, `VEMG2PoseWithInitialState`)
=====================================================  ====================================================================
``net.layers.{i}.conv``, ``.norm`` (first convolutions)  ``network.layers.{i}.conv.0``, ``.norm``
``net.layers.{i}.conv``, ``.norm`` (a stage's first)     ``network.layers.{s}.layers.conv1dblock.conv.0``, ``.norm``
``net.layers.{i}.conv``, ``.norm`` (TDS block b's conv)  ``network.layers.{s}.layers.tds_block.tds_conv_blocks.{2b}.conv2d``, ``.layer_norm``
``net.layers.{i}.fc1``, ``.fc2``, ``.norm`` (its FC)     ``...tds_conv_blocks.{2b+1}.fc_block.0``, ``.fc_block.2``, ``.layer_norm``
``net.layers.{i}.linear`` (a stage's projection)         ``network.layers.{s}.linear_layer``
``head.{j}`` (the MLP decoder)                           ``decoder.mlp.{j}``
``lstm``, ``head.1`` (the LSTM decoder)                  ``decoder.lstm``, ``decoder.mlp_out.1``
=====================================================  ====================================================================

NeuroPose (`e2t.models.neuropose.NeuroPose` -> emg2pose's `PoseModule` around its
`networks.NeuroPose`): e2t's ``body`` is one flat list (encoder blocks of 5 modules,
residual blocks, decoder blocks of 5), emg2pose's ``network.network`` a list of blocks:
encoder block k's module j ``body.{5k+j}`` is ``network.network.{k}.network.{j}``, residual
block r's ``body.{5E+r}.body.{j}`` is ``network.network.{E+r}.network.{j}``, decoder block
d's ``body.{5E+R+5d+j}`` is ``network.network.{E+R+d}.network.{j}``; ``linear`` is
``network.linear``.

Not mapped (`KeyMapError`): e2t's networks that are not emg2pose's (the stateless TDS
read-out, SensingDynamics, the CLDM) and a TDS with batch norm in its strided
convolutions (e2t's small TDS: e2t normalises after the ReLU, emg2pose's batch norm
comes before it, so the weights would not give the same outputs).
"""

from __future__ import annotations

from e2t.errors import KeyMapError

LIGHTNING_PREFIX = "model."
"""The pose module's place in emg2pose's Lightning module (`Emg2PoseModule.model`)."""


def _tds_modules(net, e2t: str, theirs: str) -> list[tuple[str, str]]:
    """(e2t module, emg2pose module) for a `TdsNetwork` at `e2t` / emg2pose's at `theirs`."""
    cfg = net.config
    if cfg.norm != "layer":
        raise KeyMapError(f"a TDS with {cfg.norm} norm in its strided convolutions has no emg2pose counterpart (emg2pose's TDS: layer norm; its batch norm comes before the ReLU, e2t's after)")
    out: list[tuple[str, str]] = []
    i = 0
    for c in range(len(cfg.convs)):
        out += [(f"{e2t}.layers.{i}.conv", f"{theirs}.layers.{c}.conv.0"), (f"{e2t}.layers.{i}.norm", f"{theirs}.layers.{c}.norm")]
        i += 1
    for s, stage in enumerate(cfg.stages, start=len(cfg.convs)):
        st = f"{theirs}.layers.{s}"
        out += [(f"{e2t}.layers.{i}.conv", f"{st}.layers.conv1dblock.conv.0"), (f"{e2t}.layers.{i}.norm", f"{st}.layers.conv1dblock.norm")]
        i += 1
        for b in range(stage.blocks):
            blk = f"{st}.layers.tds_block.tds_conv_blocks"
            out += [(f"{e2t}.layers.{i}.conv", f"{blk}.{2 * b}.conv2d"), (f"{e2t}.layers.{i}.norm", f"{blk}.{2 * b}.layer_norm")]
            out += [(f"{e2t}.layers.{i + 1}.fc1", f"{blk}.{2 * b + 1}.fc_block.0"), (f"{e2t}.layers.{i + 1}.fc2", f"{blk}.{2 * b + 1}.fc_block.2"), (f"{e2t}.layers.{i + 1}.norm", f"{blk}.{2 * b + 1}.layer_norm")]
            i += 2
        if stage.out_channels is not None:
            out.append((f"{e2t}.layers.{i}.linear", f"{st}.linear_layer"))
            i += 1
    return out


def _modules(model) -> list[tuple[str, str]]:
    from e2t.models.neuropose import NeuroPose
    from e2t.models.vemg2pose import StatefulPose

    if isinstance(model, StatefulPose):
        if model.bounded:
            raise KeyMapError("a StatefulPose for muscle controls (bounded, through a sigmoid) has no emg2pose counterpart: emg2pose predicts poses")
        out = _tds_modules(model.net, "net", "network")
        if model.config.decoder == "lstm":
            return out + [("lstm", "decoder.lstm"), ("head.1", "decoder.mlp_out.1")]
        return out + [(f"head.{j}", f"decoder.mlp.{j}") for j in range(len(model.head))]
    if isinstance(model, NeuroPose):
        if model.bounded:
            raise KeyMapError("a NeuroPose for muscle controls (bounded, through a sigmoid) has no emg2pose counterpart: emg2pose predicts poses")
        cfg = model.config
        E, R = len(cfg.encoder), len(cfg.residual)
        out = [(f"body.{5 * k + j}", f"network.network.{k}.network.{j}") for k in range(E) for j in range(5)]
        out += [(f"body.{5 * E + r}.body", f"network.network.{E + r}.network") for r in range(R)]
        out += [(f"body.{5 * E + R + 5 * d + j}", f"network.network.{E + R + d}.network.{j}") for d in range(len(cfg.decoder)) for j in range(5)]
        return out + [("linear", "network.linear")]
    raise KeyMapError(f"{type(model).__name__} is not one of emg2pose's networks (tds, tds-tracking, vemg2pose, vemg2pose-regression, neuropose): no emg2pose names to map")


def key_pairs(model) -> list[tuple[str, str]]:
    """(e2t name, emg2pose pose-module name) for every entry of `model.state_dict()`,
    in its order; a `KeyMapError` for a network that is not one of emg2pose's."""
    mods = sorted(_modules(model), key=lambda p: -len(p[0]))  # the longest module name that prefixes a key
    pairs = []
    for k in model.state_dict():
        for mine, theirs in mods:
            if k.startswith(mine + "."):
                pairs.append((k, theirs + k[len(mine) :]))
                break
        else:
            raise KeyMapError(f"{type(model).__name__}: no emg2pose name for e2t's {k!r}")
    return pairs


def to_emg2pose(model, prefix: str = "") -> dict:
    """`model`'s state dict under emg2pose's names (`prefix`: ``LIGHTNING_PREFIX`` for
    its Lightning module's)."""
    state = model.state_dict()
    return {prefix + theirs: state[mine] for mine, theirs in key_pairs(model)}


def from_emg2pose(model, state: dict, prefix: str = "", where: str = "the checkpoint") -> dict:
    """emg2pose's state dict (its pose module's, or behind `prefix`: its Lightning
    module's) as `model`'s, every entry checked: a `KeyMapError` names the entries
    `model` has no place for, those it lacks and those of another shape."""
    pairs = key_pairs(model)
    mine_state = model.state_dict()
    theirs = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
    other = sorted(k for k in state if not k.startswith(prefix))
    wanted = {t: m for m, t in pairs}
    unknown = sorted(prefix + k for k in theirs if k not in wanted) + other
    missing = sorted(prefix + t for t in wanted if t not in theirs)
    shapes = sorted(
        f"{prefix + t} ({'x'.join(map(str, tuple(theirs[t].shape)))}, e2t's {m}: {'x'.join(map(str, tuple(mine_state[m].shape)))})"
        for t, m in wanted.items() if t in theirs and tuple(theirs[t].shape) != tuple(mine_state[m].shape)
    )  # fmt: skip
    problems = []
    for what, names in (("entries e2t's network has no place for", unknown), ("entries missing", missing), ("entries of another shape", shapes)):
        if names:
            problems.append(f"{len(names)} {what}: {', '.join(names[:12])}{', ...' if len(names) > 12 else ''}")
    if problems:
        raise KeyMapError(f"{where} is not emg2pose's {type(model).__name__} as e2t builds it: " + "; ".join(problems))
    return {m: theirs[t] for m, t in pairs}


__all__ = ["LIGHTNING_PREFIX", "from_emg2pose", "key_pairs", "to_emg2pose"]
