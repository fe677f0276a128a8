"""The command line of `e2t plot`, `e2t render`, `e2t view`."""

from __future__ import annotations

import argparse

from e2t.pictures.plot import plot_store_summary, plot_stored_session, png_size, save_figure, stream_log_figure
from e2t.errors import PlotError


def _cmd_plot(args: argparse.Namespace) -> int:
    if args.stream_log:
        out = save_figure(stream_log_figure(args.store), args.out, dpi=args.dpi)
        print(f"wrote {out} ({png_size(out)})" if out.suffix.lower() == ".png" else f"wrote {out}")
        return 0
    if args.summary and args.session:
        raise PlotError(args.store, "--summary plots the whole store: give no SESSION")
    if not args.summary and not args.session:
        raise PlotError(args.store, "give a SESSION to plot (a name, or a unique part of one), or --summary")
    if args.summary:
        out = plot_store_summary(args.store, args.out, dpi=args.dpi)
    else:
        out = plot_stored_session(args.store, args.session, args.out, start=args.start, seconds=args.seconds, dpi=args.dpi)
    print(f"wrote {out} ({png_size(out)})" if out.suffix.lower() == ".png" else f"wrote {out}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from e2t.pictures.render import render_session

    kw = {}
    if args.azimuth is not None:
        kw["azimuth"] = args.azimuth
    if args.elevation is not None:
        kw["elevation"] = args.elevation
    info = render_session(
        args.store, args.session, args.out, start=args.start, seconds=args.seconds, fps=args.fps, width=args.width, height=args.height, reference=not args.no_reference, progress=not args.quiet, **kw
    )
    print(f"wrote {info.path}: {info.frames} frame{'s' if info.frames != 1 else ''} of {info.width}x{info.height} at {info.fps:g} fps in {info.seconds:.1f} s ({info.seconds_per_frame:.2f} s a frame)")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from e2t.pictures.view import view_session

    info = view_session(
        args.store, args.session, args.out, start=args.start, end=args.end, envelope_emg=args.envelope, hand=not args.no_hand,
        serve=args.serve, web=args.web, progress=not args.quiet,
    )
    print(
        f"wrote {info.out}: {info.end - info.start:.1f} s of {info.session} ({info.samples} samples, {info.frames} model frames, "
        f"{info.bodies} bodies) in {info.seconds:.1f} s; open it with `rerun {info.out}`"
    )
    return 0


def add_commands(subparsers) -> None:
    """Add ``plot``, ``render`` and ``view`` to an argparse subparsers object."""
    p = subparsers.add_parser(
        "plot",
        help="a PNG of one stored session (EMG, joint angles, tendon controls, fidelity), or --summary of a store",
        description="Plot a session of an e2t store: the EMG channels, reference vs achieved joint angles per finger, "
        "the 39 tendon controls (heat map and the most active few), frames not simulated shaded, and the session's fidelity "
        "in the title. With --summary: fidelity distributions across the store's sessions, by split and test group.",
    )
    p.add_argument("store", help="store: a local path or an fsspec URL")
    p.add_argument("session", nargs="?", help="session name (file stem), or a part of it that only one session has")
    p.add_argument("-o", "--out", required=True, help="output file (.png; .pdf and .svg work too)")
    p.add_argument("--summary", action="store_true", help="the whole store's fidelity instead of one session")
    p.add_argument("--stream-log", action="store_true", help="STORE is a stream log (e2t stream --log): latency over the stream's time")
    p.add_argument("--start", type=float, default=0.0, help="window start, seconds from the session's start (default 0)")
    p.add_argument("--seconds", type=float, default=10.0, help="window length in seconds (default 10)")
    p.add_argument("--dpi", type=int, default=100, help="pixels per inch (default 100: a 1500 px wide session figure)")
    p.set_defaults(func=_cmd_plot)

    r = subparsers.add_parser(
        "render",
        help="a video (.mp4/.gif) or still (.png) of MyoHand driven by a stored session's achieved pose, beside the reference",
        description="Render MyoHand at a stored session's achieved pose (its muscle paths coloured by activation), beside "
        "the recorded reference pose, offscreen on the CPU (MUJOCO_GL=osmesa unless set; needs Debian's libosmesa6, which "
        "`make setup` installs). A side-by-side frame of two 320x240 pictures takes about 0.1 s on two cores, after about 1 s to start.",
    )
    r.add_argument("store", help="store: a local path or an fsspec URL")
    r.add_argument("session", help="session name (file stem), or a part of it that only one session has")
    r.add_argument("-o", "--out", required=True, help="output file: .mp4 (H.264), .gif, or .png (the first frame)")
    r.add_argument("--start", type=float, default=0.0, help="window start, seconds from the session's start (default 0)")
    r.add_argument("--seconds", type=float, default=5.0, help="window length in seconds (default 5)")
    r.add_argument("--fps", type=float, default=25.0, help="video frames per second of recording time (default 25)")
    r.add_argument("--width", type=int, default=320, help="pixels, each hand (default 320)")
    r.add_argument("--height", type=int, default=240, help="pixels (default 240)")
    r.add_argument("--no-reference", action="store_true", help="only the achieved hand")
    r.add_argument("--azimuth", type=float, default=None, help="camera azimuth in degrees (default 225)")
    r.add_argument("--elevation", type=float, default=None, help="camera elevation in degrees (default -45: from above)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_render)

    v = subparsers.add_parser(
        "view",
        help="a stored session as one synchronized Rerun recording: sEMG, joint angles, controls, tracking error, MyoHand in 3D",
        description="Log a stored session for the Rerun viewer on one timeline (seconds from the session's start): the 16 sEMG "
        "channels (or their envelope), the recorded and achieved joint angles, the 39 controls and activations, the tracking "
        "error and QP status, where the pose and the controls are valid, and MyoHand's bones at the achieved pose. Needs the "
        "view extra: pip install 'e2t[view]'.",
    )
    v.add_argument("store", help="store: a local path or an fsspec URL")
    v.add_argument("session", help="session name (file stem), or a part of it that only one session has")
    where = v.add_mutually_exclusive_group(required=True)
    where.add_argument("-o", "--out", help="write a .rrd recording (open it with `rerun FILE.rrd`)")
    where.add_argument("--serve", action="store_true", help="serve it to Rerun's web viewer on this machine until Ctrl-C")
    where.add_argument("--web", action="store_true", help="as --serve, and open the web viewer in a browser")
    v.add_argument("--start", type=float, default=0.0, help="window start, seconds from the session's start (default 0)")
    v.add_argument("--end", type=float, default=None, help="window end, seconds from the session's start (default: the session's end)")
    v.add_argument("--envelope", action="store_true", help="the sEMG's RMS over 50 ms at the model rate instead of every sample")
    v.add_argument("--no-hand", action="store_true", help="leave MyoHand's 3D bones out")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_cmd_view)
