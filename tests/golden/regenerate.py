"""Regenerate the golden digests: the store `tests/golden/source` converts into
(`tests/golden/digest.json`) and MyoHand's model digest
(`python/e2t/hand/data/model_digests.json`, this machine kind and these library versions).

Run it only when the conversion's algorithm or the MyoHand model changes on purpose, or
to add the digest of a new MuJoCo / myo-sim release, and say why in the commit:

    .venv/bin/python tests/golden/regenerate.py

`tests/test_golden.py` checks every CI machine against these bits, made on another
machine (docs/distributed.md, "The same bits everywhere").
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from golden_store import SOURCE, convert_golden, golden_versions  # noqa: E402
from store_digest import store_digest  # noqa: E402


def main() -> None:
    import e2t
    import os

    os.environ["E2T_ALLOW_OTHER_MODEL"] = "1"  # the old digests are being replaced
    from e2t.hand.myohand import _model_digest_key, load_model, model_digest

    table = Path(e2t.__file__).parent / "data" / "model_digests.json"
    known = json.loads(table.read_text())
    for hand in ("right", "left"):
        known["digests"][_model_digest_key(hand)] = model_digest(load_model(hand))
    known["digests"] = dict(sorted(known["digests"].items()))
    table.write_text(json.dumps(known, indent=1) + "\n")
    with tempfile.TemporaryDirectory() as tmp:
        dst = convert_golden(Path(tmp))
        digest = {"versions": golden_versions(), "source": str(SOURCE.relative_to(HERE.parent.parent)), "store": store_digest(dst)}
    (HERE / "digest.json").write_text(json.dumps(digest, indent=1, default=list) + "\n")
    print(f"wrote {HERE / 'digest.json'} ({len(digest['store'])} entries) and {table}")


if __name__ == "__main__":
    main()
