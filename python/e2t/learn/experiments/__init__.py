"""The benchmark's experiments, one TOML file per network x task (`e2t train --list`):
`experiments()` reads them all, `experiment(name)` one of them. A file's settings are
its task, network, description and the `e2t.learn.fit.Recipe` settings it changes."""

from __future__ import annotations

from e2t.errors import TrainError


def experiments() -> dict[str, dict]:
    """The packaged experiment configurations, by name (`<task>-<network>`)."""
    import tomllib
    from importlib import resources

    out = {}
    for f in sorted(resources.files("e2t.learn.experiments").iterdir(), key=lambda p: p.name):
        if f.name.endswith(".toml"):
            with f.open("rb") as fh:
                out[f.name[: -len(".toml")]] = tomllib.load(fh)
    return out


def experiment(name: str) -> dict:
    """The experiment `name` of `experiments()`, or a TrainError naming them."""
    exps = experiments()
    if name not in exps:
        raise TrainError(f"unknown experiment {name!r}; e2t train --list shows them: {', '.join(exps)}")
    return exps[name]


__all__ = ["experiment", "experiments"]
