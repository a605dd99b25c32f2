"""``stepsight bench``: speed of the perception pipeline against the obvious reference, and every
benchmark registered in the ``stepsight.benchmarks`` entry-point group.

Figures are from synthetic frames (ray-cast scenes, with and without the D435 error model) and are
labelled so. The run is single-threaded; median and p99 per stage and in total, and the speed-up
measured in the same run on the same frames. This is a benchmark, not a test: it asserts nothing.
"""

from __future__ import annotations

import os


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmark the perception pipeline (and registered benchmarks)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a short run (8 scenes, 5 repeats)")
    p.add_argument("--seed", type=int, default=1, help="scene seed (default 1)")
    p.add_argument("--repeats", type=int, default=None, help="runs of the pipeline per frame (default 20, quick 5)")
    p.add_argument("--scenes", type=int, default=None, help="number of scenes (default 24, quick 8)")
    p.add_argument("--only", choices=("all", "perception", "registered"), default="all",
                   help="which benchmarks to run (default all)")
    p.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..bench import format_report, run_perception_benchmark, run_registered_benchmarks
    from ..cli import CommandError

    if args.repeats is not None and args.repeats < 1:
        raise CommandError(f"--repeats: expected >= 1, got {args.repeats}")
    if args.scenes is not None and args.scenes < 1:
        raise CommandError(f"--scenes: expected >= 1, got {args.scenes}")
    out = {}
    perception = None
    if args.only in ("all", "perception"):
        perception = run_perception_benchmark(quick=args.quick, seed=args.seed, repeats=args.repeats,
                                              n_scenes=args.scenes)
        out.update(perception)
    others = run_registered_benchmarks(quick=args.quick) if args.only in ("all", "registered") else {}
    for name, figs in others.items():
        out[name] = figs
    try:
        out["load_average_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    if perception is not None:
        print(format_report(perception, others))
    else:
        print(format_report_others(others))
    print(f"load average (1 min) during the run: {out.get('load_average_1min', float('nan')):.2f} "
          f"on {os.cpu_count()} cores (other processes slow every figure alike)")
    if args.json:
        from ..jsonio import write_json

        write_json(args.json, out)
    return 0


def format_report_others(others: dict) -> str:
    lines = []
    for name, figs in others.items():
        lines.append(f"{name} benchmark")
        lines += [f"  {k}: {v}" for k, v in figs.items()]
    return "\n".join(lines) or "no registered benchmarks"
