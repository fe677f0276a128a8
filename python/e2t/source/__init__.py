"""The source side: emg2pose's session files and metadata.csv, read strictly and
reconciled (`emg2pose`), the splits, a synthetic dataset of the same format with ground
truth (`synth`), and `e2t inspect`'s summary (`summary`)."""

from e2t.source.emg2pose import Problem, Session, SessionMeta, Source, UnreadableSource, open_source, read_session, source_stat, split_filter

__all__ = ["Problem", "Session", "SessionMeta", "Source", "UnreadableSource", "open_source", "read_session", "source_stat", "split_filter"]
