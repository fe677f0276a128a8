"""The golden conversion (tests/golden): a small committed emg2pose-format source (2
sessions of 1 s, a right and a left hand, measured with noise, spikes, an IK gap and
dropped samples, made once by ``e2t synth``), converted with the default parameters."""

from __future__ import annotations

from pathlib import Path

SOURCE = Path(__file__).resolve().parent / "golden" / "source"
DIGEST = Path(__file__).resolve().parent / "golden" / "digest.json"


def convert_golden(tmp: Path) -> Path:
    from e2t.convert.driver import convert

    dst = tmp / "golden.zarr"
    rep = convert(SOURCE, dst, workers=0, progress=False)
    assert rep.exit_code == 0, rep.table()
    return dst


def golden_versions() -> dict[str, str]:
    """What the golden bits depend on besides e2t's code: the model's libraries."""
    from importlib.metadata import version

    return {"mujoco": version("mujoco"), "myo-sim": version("myo-sim")}
