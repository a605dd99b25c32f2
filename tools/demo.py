"""The demo `make demo` runs (grows with each issue)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def demo_eval_sample(out: Path) -> int:
    """Issue 3: evaluate the committed synthetic dataset (datasets/sample) and print the table."""
    from perception.cli import main as stepsight

    print("== stepsight eval datasets/sample (synthetic D435i recordings, refined mode, ground-truth pose)")
    return stepsight(["eval", str(ROOT / "datasets" / "sample"), "--no-progress", "--json",
                      str(out / "sample-eval.json")])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default="out", help="folder for the demo's outputs (default out)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rc = 0
    for step in (demo_eval_sample,):
        rc = max(rc, step(out))
    return rc


if __name__ == "__main__":
    sys.exit(main())
