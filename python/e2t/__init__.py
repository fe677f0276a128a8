"""e2t: emg2tendon data, made and served.

Reads emg2pose sessions, computes MyoHand muscle (tendon) controls that reproduce
their hand pose, stores the result and feeds it to training code.
"""

from e2t.tendon import simulate  # the module: e2t.tendon.simulate.simulate, .simulate_session, .start_state (scores: e2t.learn.sim_eval)
from e2t._core import __version__
from e2t.errors import E2TError, SourceError
from e2t.loader import WindowDataset
from e2t.source.emg2pose import Session, SessionMeta, read_session
from e2t.source.metadata import Problem, Source, open_source, split_filter
from e2t.store import Store, open_store
from e2t.tendon.params import Params, PRESETS
from e2t.tendon.loop import compute_tendons, TendonResult
from e2t.tendon.simulate import simulate_session

__all__ = [
    "E2TError",
    "PRESETS",
    "Params",
    "Problem",
    "Session",
    "SessionMeta",
    "Source",
    "SourceError",
    "Store",
    "TendonResult",
    "WindowDataset",
    "__version__",
    "compute_tendons",
    "open_store",
    "open_source",
    "read_session",
    "simulate",
    "simulate_session",
    "split_filter",
]
