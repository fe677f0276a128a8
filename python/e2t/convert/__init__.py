"""`e2t convert`: the driver (`driver`: selection, the store's lock, resumption, the
manifest), one session's conversion (`task`), the local worker pool (`pool`) and the
Dask cluster (`dask`), and `e2t validate` (`validate`)."""

from e2t.convert.driver import ConvertReport, convert, info, validate
from e2t.errors import ConvertError

__all__ = ["ConvertError", "ConvertReport", "convert", "info", "validate"]
