"""emg2pose's own code as a test oracle (``E2T_EMG2POSE``: its checkout; CC BY-NC-SA,
imported here, never copied into e2t).

`oracle()` imports emg2pose's package from the checkout, or gives the reason it cannot
(for pytest.skip): its `kinematics.py` is loaded with postponed annotations (Python >= 3.11
cannot evaluate its module-level ``NamedTuple | Any``), and pandas, which only its
analysis helpers use, is stood in for while `emg2pose.utils` imports when it is not
installed (and taken out of `sys.modules` after). `lightning_module(name)` builds the
`Emg2PoseModule` of experiment `name` from its own configs (Hydra's compose of
`config/base.yaml` with ``experiment=name``), as its `train.py` does. `perturbed` makes a
network's every weight count (conftest's `ns` fixture is the oracle, or a skip saying why).
"""

from __future__ import annotations

import importlib.util
import os
import sys
import types
from pathlib import Path

EMG2POSE = os.environ.get("E2T_EMG2POSE")
NOT_SET = "E2T_EMG2POSE is not set: the parity tests need emg2pose's checkout (github.com/facebookresearch/emg2pose; CC BY-NC-SA, which e2t does not ship)"

_cache: dict = {}


def _load_kinematics(root: Path) -> None:
    name = "emg2pose.kinematics"
    if name in sys.modules:
        return
    path = root / "emg2pose" / "kinematics.py"
    mod = types.ModuleType(name)
    mod.__file__ = str(path)
    mod.__package__ = "emg2pose"
    sys.modules[name] = mod
    try:
        exec(compile("from __future__ import annotations\n" + path.read_text(), str(path), "exec"), mod.__dict__)
    except BaseException:
        sys.modules.pop(name, None)
        raise


def oracle():
    """(emg2pose's modules as a namespace, None) or (None, why not)."""
    if "ns" in _cache or "why" in _cache:
        return _cache.get("ns"), _cache.get("why")
    if not EMG2POSE:
        _cache["why"] = NOT_SET
        return None, NOT_SET
    root = Path(EMG2POSE).resolve()
    try:
        import pytorch_lightning  # noqa: F401  (imported before any stand-in: it probes for pandas)
        import torch  # noqa: F401

        sys.path.insert(0, str(root))
        try:
            import emg2pose  # noqa: F401

            _load_kinematics(root)
            stand_in = importlib.util.find_spec("pandas") is None and "pandas" not in sys.modules
            if stand_in:
                sys.modules["pandas"] = types.ModuleType("pandas")
            try:
                import emg2pose.utils  # noqa: F401
            finally:
                if stand_in:
                    sys.modules.pop("pandas", None)
            from emg2pose import lightning, metrics, networks, pose_modules, train, transforms
            from hydra import compose, initialize_config_dir
        finally:
            sys.path.remove(str(root))
    except Exception as e:  # ImportError, or its code failing to load here
        why = f"emg2pose at {root} cannot be imported here ({type(e).__name__}: {e}); its dependencies: hydra-core, omegaconf, pytorch_lightning, joblib, scipy"
        _cache["why"] = why
        return None, why
    ns = types.SimpleNamespace(root=root, lightning=lightning, metrics=metrics, networks=networks, pose_modules=pose_modules, train=train, transforms=transforms, compose=compose, initialize_config_dir=initialize_config_dir)
    _cache["ns"] = ns
    return ns, None


def config(name: str):
    """emg2pose's composed configuration for experiment `name` (`config/experiment/<name>.yaml`)."""
    ns, why = oracle()
    if ns is None:
        raise RuntimeError(why)
    with ns.initialize_config_dir(config_dir=str(ns.root / "config"), version_base="1.1"):
        return ns.compose(config_name="base", overrides=[f"experiment={name}"])


def lightning_module(name: str):
    """emg2pose's `Emg2PoseModule` of experiment `name`, built by its `make_lightning_module`."""
    ns, _ = oracle()
    return ns.train.make_lightning_module(config(name))


__all__ = ["EMG2POSE", "NOT_SET", "config", "lightning_module", "oracle"]


def perturbed(model, seed=0):
    """Untrained norms are ones and zeros: every parameter and floating buffer perturbed,
    so that no layer is an identity the comparison could not see through."""
    import torch

    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g, dtype=p.dtype))
        for b in model.buffers():
            if b.dtype.is_floating_point:
                b.add_(0.05 * torch.rand(b.shape, generator=g, dtype=b.dtype))
    return model
