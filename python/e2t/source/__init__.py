"""The source side: emg2pose's session files and metadata.csv, read strictly and
reconciled (`emg2pose`: one session file; `files`: a file's bytes, externals and checksum; `metadata`: the folder, metadata.csv and the splits), a synthetic dataset of the same format with ground
truth (`synth`), and `e2t inspect`'s summary (`summary`)."""

from e2t.source.emg2pose import Session, SessionMeta, read_session
from e2t.source.files import source_stat
from e2t.errors import UnreadableSource
from e2t.source.metadata import Problem, Source, open_source, split_filter

__all__ = ["Problem", "Session", "SessionMeta", "Source", "UnreadableSource", "open_source", "read_session", "source_stat", "split_filter"]
