"""What the pictures show: a stored session picked by its name (or a part of it only one
session has) and a window of it checked against its length. Shared by `e2t.pictures.plot` and
`e2t.pictures.render`, so neither needs the other."""

from __future__ import annotations

import math

from e2t.errors import E2TError


def resolve_session(store, name: str) -> str:
    """A converted session of `store` by name (file stem), or by a part of its name that
    only one converted session has. Errors name the store and list some candidates."""
    from e2t.errors import StoreError

    names = store.sessions()
    if name in names:
        return name
    if name in store.manifest["filename"].to_list():
        store.session(name)  # raises the store's own error: failed, pending, incomplete
    hits = [n for n in names if name in n]
    if len(hits) == 1:
        return hits[0]
    if not names:
        raise StoreError(store.url, f"no session {name!r}: the store has no converted sessions")
    if hits:
        more = ", ..." if len(hits) > 4 else ""
        raise StoreError(store.url, f"session {name!r} is ambiguous: {len(hits)} sessions match ({', '.join(hits[:4])}{more})")
    more = ", ..." if len(names) > 3 else ""
    raise StoreError(store.url, f"no session {name!r} (it has {len(names)}: {', '.join(names[:3])}{more}; `e2t info` summarises them)")


def check_window(session, start: float, seconds: float | None, error: type[E2TError]) -> tuple[float, float]:
    """[start, end) seconds of a stored session, checked against its length; `error`
    (an E2TError taking where and problem) is raised, naming the session."""
    dur = float(session.duration)
    where = f"{session.store.url}: session {session.name!r}"
    if not math.isfinite(start) or start < 0:
        raise error(where, f"--start must be >= 0, got {start:g}")
    if start >= dur:
        raise error(where, f"--start {start:g} s is past its end (it is {dur:.2f} s long)")
    if seconds is not None and (not math.isfinite(seconds) or seconds <= 0):
        raise error(where, f"--seconds must be > 0, got {seconds:g}")
    return start, dur if seconds is None else min(dur, start + seconds)
