"""The command line of `e2t calibrate-joints`."""

from __future__ import annotations

from e2t.hand.umetrack import HAND_MODEL_RELPATH
from e2t.hand.calibrate import DEFAULT_STRUCTURE, ROTATIONS, STRUCTURES, calibrate_joint_map


def _cmd_calibrate(args) -> int:
    import json
    import sys

    command = "e2t calibrate-joints --emg2pose PATH" + (f" --structure {args.structure}" if args.structure != DEFAULT_STRUCTURE else "") + (f" --palm {args.palm}" if args.palm != "twist" else "") + (f" --seed {args.seed}" if args.seed else "")
    jm, cal = calibrate_joint_map(args.emg2pose, structure=args.structure, seed=args.seed, refine_rotation=args.palm, progress=not args.quiet, command=command)
    hm = jm.calibration["hand_model"]
    print(f"UmeTrack hand model {hm['file']} (sha256 {hm['sha256'][:12]}..., a {hm['handedness']} hand{', mirrored' if hm['mirrored'] else ''}) against MyoHand (MuJoCo)")
    print(f"{cal.sampling['n_eval']} poses uniform within MyoHand's ranges, seed {args.seed}:")
    print(cal.table())
    print()
    print(f"{'joint':<16}{'myohand':<20}{'q_myohand = ...':<44}")
    for row in jm.to_dict()["joints"]:
        terms = " ".join(f"{a:+.3f} {n}" for n, a in row["coefficients"].items())
        print(f"{row['emg2pose']:<16}{row['myohand']:<20}{terms} {row['offset']:+.3f}")
    if args.output:
        with open(args.output, "w") as f:
            json.dump(jm.to_dict(), f, indent=1)
            f.write("\n")
        print(f"wrote {args.output} (digest {jm.digest()}); use it with e2t convert --joint-map {args.output}")
    else:
        print("(nothing written: -o FILE writes the map)", file=sys.stderr)
    return 0


def add_commands(subparsers) -> None:
    """Add ``calibrate-joints`` to an argparse subparsers object."""
    c = subparsers.add_parser("calibrate-joints", help="fit the emg2pose -> MyoHand joint map from the two hand models (needs an emg2pose checkout)")
    c.add_argument("--emg2pose", required=True, metavar="PATH", help=f"an emg2pose checkout (github.com/facebookresearch/emg2pose): its root, holding {HAND_MODEL_RELPATH}")
    c.add_argument("-o", "--output", metavar="FILE", help="write the joint map here (JSON)")
    c.add_argument("--structure", choices=STRUCTURES, default=DEFAULT_STRUCTURE, help="free entries of A: digit (a 4x4 block per digit, default), thumb-cmc (the diagonal and the thumb's CMC 2x2 block) or diagonal")
    c.add_argument("--palm", choices=ROTATIONS, default="twist", help="after registering the palms by their points, refine their rotation with the map: about the palm's long axis (twist, default), about any axis (full), or not (none)")
    c.add_argument("--seed", type=int, default=0, help="pose sampling seed (default 0)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_calibrate)
