"""``stepsight make-dataset``: generate a labelled synthetic dataset of D435i recordings.

Each recording is a stretch of late stance (depth + accel + gyro) written through pyrealsense2;
``dataset.json`` labels its frames (``datasets/README.md``). All of it is synthetic.
"""

from __future__ import annotations

import shlex
import sys

from ..cli import CommandError


def register(subparsers) -> None:
    p = subparsers.add_parser("make-dataset", help="generate a labelled synthetic dataset of D435i recordings",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("out", metavar="OUT", help="output folder (gets dataset.json and recordings/)")
    p.add_argument("--preset", choices=("paper", "wide"), default="paper",
                   help="paper: level, 4/8/16 cm step-overs and 16 cm step-ons at 15-70 cm; wide: 1-25 cm at "
                        "10-150 cm, lateral offsets, distractors, staircases, harder noise (default paper)")
    p.add_argument("--n", type=int, required=True, help="number of samples")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--frames", type=int, default=6, help="depth frames per recording (default 6, at --fps)")
    p.add_argument("--samples-per-recording", type=int, default=None,
                   help="frames of each recording that become samples (default: all)")
    p.add_argument("--format", choices=("db3", "bag"), default="db3",
                   help="db3 (pyrealsense2's recorder) or bag (legacy ROS 1, librealsense format v3)")
    p.add_argument("--resolution", default="848x480", help="D435 depth mode WxH (default 848x480)")
    p.add_argument("--fps", type=int, default=30, help="depth frame rate (default 30)")
    p.add_argument("--jobs", type=int, default=1, help="parallel workers (default 1; -1 = all cores)")
    p.add_argument("--force", action="store_true", help="overwrite an existing dataset in OUT")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..dataset import make_dataset

    try:
        w, h = (int(v) for v in args.resolution.lower().split("x"))
    except ValueError:
        raise CommandError(f"--resolution: expected WIDTHxHEIGHT such as 848x480, got {args.resolution!r}") from None
    try:
        path = make_dataset(args.out, args.preset, args.n, args.seed, frames_per_recording=args.frames,
                            samples_per_recording=args.samples_per_recording, fmt=args.format, width=w, height=h,
                            fps=args.fps, jobs=args.jobs, force=args.force, progress=not args.no_progress,
                            command="stepsight make-dataset " + " ".join(shlex.quote(a) for a in sys.argv[2:]))
    except FileExistsError as e:
        raise CommandError(str(e)) from None
    print(f"wrote {path} ({args.n} synthetic samples, preset {args.preset}, seed {args.seed})")
    return 0
