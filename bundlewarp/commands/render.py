"""``bundlewarp render``: an animation (GIF, MP4) or a USD stage of one trial of a run folder."""

from __future__ import annotations

import importlib.util
import os

NAME = "render"
ORDER = 30
HELP = "animate one trial of a run folder (GIF/MP4: methods side by side) or write it as a USD stage"


def add_arguments(p) -> None:
    p.add_argument("run_dir", metavar="RUN_FOLDER", help="a folder written by `bundlewarp run` (runs/<scene>-...)")
    p.add_argument("--trial", type=int, default=0, help="trial (world) index, 0-based (default: 0)")
    p.add_argument("--format", default="gif", choices=("gif", "mp4", "usd"),
                   help="gif (Pillow), mp4 (needs imageio-ffmpeg or ffmpeg), usd (usd-core stage for "
                        "usdview/Omniverse) (default: gif)")
    p.add_argument("--method", action="append", default=None,
                   help="repeatable or comma-separated; methods of the run to show side by side "
                        "(default: every method the run evaluated)")
    p.add_argument("--frames", type=int, default=60, help="GIF/MP4 frames, evenly spaced over the trial (default: 60)")
    p.add_argument("--fps", type=float, default=12.0, help="GIF/MP4 frames per second (default: 12)")
    p.add_argument("--dpi", type=int, default=80, help="GIF/MP4 dots per inch (default: 80)")
    p.add_argument("--stride", type=int, default=5, help="USD: one time sample every this many control steps (default: 5)")
    p.add_argument("--output", default=None,
                   help="file to write (default: RUN_FOLDER/render-trial<K>.<gif|mp4|usda>)")


def main(args) -> int:
    from ..experiments.render import render_animation
    from ..experiments.trial_view import load_trial
    from ..experiments.usd_stage import write_usd

    if not os.path.isdir(args.run_dir):
        raise ValueError(f"run_dir: {args.run_dir!r} is not a folder; accepted: a folder written by `bundlewarp run`")
    for name, value, ok, accepted in (("frames", args.frames, args.frames >= 2, ">= 2"),
                                      ("fps", args.fps, args.fps > 0, "> 0"), ("dpi", args.dpi, args.dpi >= 10, ">= 10"),
                                      ("stride", args.stride, args.stride >= 1, ">= 1")):
        if not ok:  # before the (slow) scene is built
            raise ValueError(f"{name}: got {value}; accepted: {accepted}")
    need = ("pxr",) if args.format == "usd" else ("matplotlib", "imageio")
    if missing := [m for m in need if importlib.util.find_spec(m) is None]:
        extra = "usd" if args.format == "usd" else "plot"
        raise ValueError(f"format: {args.format} needs {missing} (not installed): pip install 'bundlewarp[{extra}]'")
    methods = tuple(x for item in (args.method or []) for x in item.split(",") if x) or None
    ext = "usda" if args.format == "usd" else args.format
    out = args.output or os.path.join(args.run_dir, f"render-trial{args.trial}.{ext}")
    view = load_trial(args.run_dir, args.trial, methods)
    if args.format == "usd":
        write_usd(view, out, stride=args.stride)
    else:
        render_animation(view, out, args.format, frames=args.frames, fps=args.fps, dpi=args.dpi)
    print(out)
    return 0
