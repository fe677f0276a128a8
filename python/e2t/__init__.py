"""e2t: emg2tendon data, made and served.

Reads emg2pose sessions, computes MyoHand muscle (tendon) controls that reproduce
their hand pose, stores the result and feeds it to training code.
"""

from e2t._core import __version__

__all__ = ["__version__"]
