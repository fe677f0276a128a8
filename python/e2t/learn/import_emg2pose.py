"""emg2pose's checkpoints as e2t's (`e2t import-emg2pose`).

emg2pose's Lightning checkpoints (`regression_vemg2pose.ckpt`, `tracking_vemg2pose.ckpt`,
`regression_neuropose.ckpt`, ...; its `Emg2PoseModule` saved by Lightning) hold the
pose module's weights under `e2t.models.emg2pose_keys.LIGHTNING_PREFIX` and its Hydra
configuration (`hyper_parameters`: OmegaConf objects). `read_emg2pose_checkpoint`
reads one without running its pickled code and without OmegaConf: tensors, plain
containers and numbers come back as they are, every other object as an inert
`Opaque` record of its class name and state (nothing it names is imported or called).
`experiment_of` tells which of emg2pose's five experiments it is (its configuration,
else its weights), `config_problems` what in its configuration e2t's network of that
experiment would not reproduce, and `import_emg2pose` builds e2t's network (`
e2t.models.EMG2POSE_CONFIG`), loads the weights through the key map (every entry
checked: `KeyMapError` names those unknown, missing or of another shape) and writes
it as an e2t checkpoint (`e2t.learn.checkpoint.save`), which `e2t evaluate`,
`e2t train --resume` (fine-tuning from its weights) and `e2t stream` take.
"""

from __future__ import annotations

import collections
import pickle
from pathlib import Path

from e2t.errors import KeyMapError, TrainError

EXPERIMENTS = ("regression_emg2pose", "tracking_emg2pose", "regression_vemg2pose", "tracking_vemg2pose", "regression_neuropose")


class Opaque(dict):
    """An object of a checkpoint that e2t does not rebuild: `cls` its module and class
    name, its pickled state in `state` (and any items, as a dict's); nothing is run."""

    cls = "?"
    args: tuple = ()
    state = None

    def __init__(self, *args, **kwargs):  # called with the pickled arguments: kept, not used
        super().__init__()
        self.args = args

    def __setstate__(self, state):
        self.state = state

    def append(self, v):
        self.__dict__.setdefault("items_list", []).append(v)

    def extend(self, vs):
        self.__dict__.setdefault("items_list", []).extend(vs)

    def __repr__(self):
        return f"<{self.cls}>"


def _opaque(module: str, name: str):
    return type(name, (Opaque,), {"cls": f"{module}.{name}"})


def _allowed(module: str, name: str):
    import torch

    if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_parameter", "_rebuild_parameter_with_state", "_rebuild_tensor"):
        return getattr(torch._utils, name)
    if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
        return getattr(torch, name)
    if (module, name) in (("torch", "Size"), ("torch", "device")):
        return getattr(torch, name)
    if (module, name) == ("collections", "OrderedDict"):
        return collections.OrderedDict
    if module == "builtins" and name in ("set", "frozenset", "slice", "complex", "bytearray"):
        return getattr(__import__("builtins"), name)
    return None


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        got = _allowed(module, name)
        return got if got is not None else _opaque(module, name)


class _InertPickle:
    """A pickle module for `torch.load` whose unpickler rebuilds tensors and plain data
    only (everything else an `Opaque`)."""

    Unpickler = _Unpickler
    UnpicklingError = pickle.UnpicklingError

    @staticmethod
    def load(f, **kwargs):
        return _Unpickler(f, **kwargs).load()


def read_emg2pose_checkpoint(path) -> dict:
    """emg2pose's Lightning checkpoint as a dict, its tensors on the CPU, its other
    objects `Opaque` (see the module's docstring)."""
    import torch

    from e2t.regular import open_regular

    try:
        f = open_regular(path)
    except OSError as e:
        raise TrainError(f"{path}: cannot read the checkpoint: {e.strerror or e}") from None
    with f:
        try:
            ck = torch.load(f, map_location="cpu", weights_only=False, pickle_module=_InertPickle)  # only _Unpickler's classes: no pickled code runs
        except (OSError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError, TypeError, AttributeError) as e:
            raise TrainError(f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ck, dict) or not isinstance(ck.get("state_dict"), dict):
        raise TrainError(f"{path}: not a Lightning checkpoint (no state_dict)")
    return ck


def plain(obj, root=None):
    """An `Opaque` OmegaConf container or node (DictConfig, ListConfig, AnyNode, ...) as
    plain dicts, lists and values; a "${a.b}" interpolation looked up in `root`."""
    if isinstance(obj, Opaque):
        st = obj.state if isinstance(obj.state, dict) else {}
        if "_content" in st:
            return plain(st["_content"], root)
        if "_val" in st:
            return plain(st["_val"], root)
        return {k: plain(v, root) for k, v in obj.items()} if len(obj) else obj
    if isinstance(obj, dict):
        return {k: plain(v, root) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v, root) for v in obj]
    if isinstance(obj, str) and obj.startswith("${") and obj.endswith("}") and root is not None:
        node = root
        for part in obj[2:-1].split("."):
            node = node.get(part) if isinstance(node, dict) else None
        return obj if node is None else node
    return obj


def _root(conf):
    """The top of the OmegaConf tree an `Opaque` config belongs to (its `_parent` chain), plain."""
    node, top = conf, conf
    while isinstance(node, Opaque) and isinstance(node.state, dict):
        top, node = node, node.state.get("_parent")
    return plain(top)


def hyper_parameters(ck: dict) -> dict:
    """The checkpoint's `Emg2PoseModule` arguments as plain data ({} when it has none):
    `network_conf` (the pose module's configuration, interpolations resolved against
    the whole configuration), `provide_initial_pos`, `loss_weights`, ..."""
    hp = ck.get("hyper_parameters")
    if not isinstance(hp, dict):
        return {}
    out = {}
    for k, v in hp.items():
        out[k] = plain(v, _root(v) if isinstance(v, Opaque) else None)
    net = out.get("network_conf")
    if isinstance(net, dict) and isinstance(net.get("network"), str) and isinstance(hp.get("network_conf"), Opaque):
        out["network_conf"]["network"] = plain(net["network"], _root(hp["network_conf"]))
    return out


def _target(d) -> str:
    return str(d.get("_target_", "")).rsplit(".", 1)[-1] if isinstance(d, dict) else ""


def experiment_of(ck: dict, prefix: str = "model.") -> str:
    """Which of emg2pose's experiments (`EXPERIMENTS`) a checkpoint is: from its pose
    module's configuration when it has one, else from its weights (the MLP decoder's
    regression and tracking differ only in the configuration: a TrainError then)."""
    hp = hyper_parameters(ck)
    net = hp.get("network_conf") if isinstance(hp.get("network_conf"), dict) else None
    state = ck["state_dict"]
    if net is not None:
        kind, dec = _target(net), _target(net.get("decoder"))
        track = bool(hp.get("provide_initial_pos", False))
        found = {
            ("PoseModule", ""): "regression_neuropose" if _target(net.get("network")) == "NeuroPose" and not track else None,
            ("StatePoseModule", "MLP"): "tracking_emg2pose" if track else "regression_emg2pose",
            ("StatePoseModule", "SequentialLSTM"): "tracking_vemg2pose" if track else None,
            ("VEMG2PoseWithInitialState", "SequentialLSTM"): "regression_vemg2pose" if not track else None,
        }.get((kind, dec))
        if found is None:
            raise TrainError(f"a {kind or '?'} pose module with a {dec or 'no'} decoder (provide_initial_pos {track}) is none of emg2pose's experiments e2t reproduces ({', '.join(EXPERIMENTS)})")
        return found
    if any(k.startswith(prefix + "network.network.") for k in state):
        return "regression_neuropose"
    out = state.get(prefix + "decoder.mlp_out.1.weight")
    if out is not None:
        return "regression_vemg2pose" if out.shape[0] == 40 else "tracking_vemg2pose"
    if any(k.startswith(prefix + "decoder.mlp.") for k in state):
        raise TrainError("the checkpoint has no configuration, and its MLP decoder's weights are regression_emg2pose's and tracking_emg2pose's alike: name the experiment (--experiment)")
    raise TrainError("the checkpoint's weights are none of emg2pose's experiments (no TDS decoder, no NeuroPose)")


def config_problems(experiment: str, hp: dict, model) -> list[str]:
    """What the checkpoint's configuration (`hyper_parameters`) sets otherwise than e2t's
    network of `experiment` (`model`) computes: settings that no weight shape shows
    (strides, pooling, the decoder's scale, the rollout rate, the position steps)."""
    net = hp.get("network_conf")
    if not isinstance(net, dict):
        return []
    got: dict[str, object] = {}
    want: dict[str, object] = {}
    inner = net.get("network") if isinstance(net.get("network"), dict) else {}
    if experiment == "regression_neuropose":
        cfg = model.config
        got["encoder pooling"] = [tuple(b.get("max_pool_size", ())) for b in inner.get("encoder_blocks", [])]
        want["encoder pooling"] = [tuple(p) for _, p in cfg.encoder]
        got["decoder upsampling"] = [tuple(b.get("upsampling", ())) for b in inner.get("decoder_blocks", [])]
        want["decoder upsampling"] = [tuple(u) for _, u in cfg.decoder]
        got["kernels"] = sorted({tuple(b.get("kernel_size", ())) for k in ("encoder_blocks", "residual_blocks", "decoder_blocks") for b in inner.get(k, [])})
        want["kernels"] = [tuple(cfg.kernel)]
        got["predict_vel"], want["predict_vel"] = bool(net.get("predict_vel", False)), False
    else:
        cfg = model.config
        got["convolutions (kernel, stride)"] = [(b.get("kernel_size"), b.get("stride")) for b in inner.get("conv_blocks", [])]
        want["convolutions (kernel, stride)"] = [(c.kernel, c.stride) for c in cfg.tds.convs]
        got["stages (kernel, stride)"] = [(s.get("in_conv_kernel_width"), s.get("in_conv_stride")) for s in inner.get("tds_stages", [])]
        want["stages (kernel, stride)"] = [(s.in_kernel, s.in_stride) for s in cfg.tds.stages]
        dec = net.get("decoder") if isinstance(net.get("decoder"), dict) else {}
        got["decoder scale"], want["decoder scale"] = float(dec.get("scale", 1.0)), float(cfg.scale)
        got["rollout_freq"], want["rollout_freq"] = float(net.get("rollout_freq", 50)), float(cfg.rollout_hz)
        got["state_condition"], want["state_condition"] = bool(net.get("state_condition", True)), bool(cfg.state_condition)
        if experiment == "regression_vemg2pose":
            got["num_position_steps"], want["num_position_steps"] = int(net.get("num_position_steps", 0)), int(cfg.num_position_steps)
        else:
            got["predict_vel"], want["predict_vel"] = bool(net.get("predict_vel", False)), bool(cfg.predict_vel)
        if _target(dec) == "MLP":
            got["decoder layer_norm"], want["decoder layer_norm"] = bool(dec.get("layer_norm", False)), bool(cfg.layer_norm)
    return [f"{k}: the checkpoint's {got[k]}, e2t's {want[k]}" for k in want if got[k] != want[k]]


def import_emg2pose(path, out=None, *, experiment: str | None = None):
    """e2t's network of emg2pose's checkpoint `path`, its weights loaded (eval mode), and
    the metadata written with it; saved as an e2t checkpoint at `out` when given.
    `experiment`: one of `EXPERIMENTS` (default: the checkpoint's, `experiment_of`;
    given, it must agree with the checkpoint's configuration)."""
    from e2t.learn.checkpoint import save
    from e2t.learn.tasks import task
    from e2t.models import EMG2POSE_CONFIG, build
    from e2t.models.emg2pose_keys import LIGHTNING_PREFIX, from_emg2pose

    ck = read_emg2pose_checkpoint(path)
    if experiment is not None and experiment not in EXPERIMENTS:
        raise TrainError(f"unknown emg2pose experiment {experiment!r}; e2t reproduces {', '.join(EXPERIMENTS)}")
    hp = hyper_parameters(ck)
    found = experiment_of(ck, LIGHTNING_PREFIX) if (experiment is None or hp.get("network_conf")) else experiment
    if experiment is not None and found != experiment:
        raise TrainError(f"{path}: its configuration is emg2pose's {found}, not {experiment}")
    name = {v: k for k, v in EMG2POSE_CONFIG.items()}[found]
    model = build(name, task("emg2pose"))
    problems = config_problems(found, hp, model)
    if problems:
        raise KeyMapError(f"{path}: emg2pose's {found} configured otherwise than e2t's {name}: " + "; ".join(problems))
    model.load_state_dict(from_emg2pose(model, ck["state_dict"], LIGHTNING_PREFIX, where=str(path)))
    model.eval()
    source = {"emg2pose_checkpoint": Path(path).name, "emg2pose_experiment": found}
    for k in ("epoch", "global_step", "pytorch-lightning_version"):
        if isinstance(ck.get(k), (int, str)):
            source[k.replace("-", "_")] = ck[k]
    meta = {"task": "emg2pose", "name": name, "recipe": {"imported": source}}
    if out is not None:
        save(model, out, "emg2pose", network=name, recipe=meta["recipe"])
    return model, meta


__all__ = ["EXPERIMENTS", "Opaque", "config_problems", "experiment_of", "hyper_parameters", "import_emg2pose", "plain", "read_emg2pose_checkpoint"]
