"""``stepsight eval``: run the perception pipeline on a labelled dataset and report its accuracy.

The table is by task, height and distance bin: detection of obstacles in view, false obstacles on
level ground, height and distance errors (mean and max), fallbacks and invalid frames; a missing or
corrupt recording is reported as invalid and the evaluation goes on. ``--json`` writes the same
figures (and per bin) for scripts; throughput is measured by the run itself.
"""

from __future__ import annotations



def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate the perception pipeline on a labelled dataset",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", metavar="DATASET", help="dataset folder (with dataset.json)")
    p.add_argument("--mode", choices=("paper", "refined"), default="refined", help="pipeline mode (default refined)")
    p.add_argument("--pose", choices=("gt", "leg", "accel", "accel-raw"), default="gt",
                   help="camera pose: ground truth; the leg state (with its sensor errors); the "
                        "accelerometer + the RANSAC ground plane under the toe (accel); or pitch/roll "
                        "from the accelerometer alone with the plane for the height (accel-raw) (default gt)")
    p.add_argument("--jobs", type=int, default=1, help="parallel workers (default 1; -1 = all cores)")
    p.add_argument("--json", metavar="OUT", help="write the report as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..dataset import evaluate, format_report, load_dataset

    ds = load_dataset(args.dataset)
    report = evaluate(ds, mode=args.mode, pose=args.pose, jobs=args.jobs, progress=not args.no_progress)
    print(format_report(report))
    if args.json:
        from ..jsonio import write_json

        write_json(args.json, report)
    return 0
