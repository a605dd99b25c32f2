"""`make demo`: a real run of every stage on data the repository ships or generates.

1. `stepsight eval` on the committed synthetic dataset `datasets/sample` (refined and paper modes).
2. `stepsight estimate` on one depth frame of that dataset's RealSense recordings, pose from its label.
3. `stepsight simulate --preset quick` with camera perception in the loop (synthetic).
4. `stepsight view --simulate --save` writes a rerun recording of one step-over to open later.

Each step runs the installed `stepsight` command exactly as a researcher would type it; the
commands are printed before they run. Every figure here is from synthetic data.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(cmd: list[str]) -> None:
    print(f"\n$ {shlex.join(cmd)}", flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out", help="folder for the demo's outputs (default out/)")
    args = p.parse_args(argv)
    out = (ROOT / args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    exe = str(Path(sys.executable).with_name("stepsight"))
    sample = ROOT / "datasets" / "sample"

    print("stepsight demo: all data below is SYNTHETIC (stepsight's D435/D435i simulator and simulated user).")
    run([exe, "eval", str(sample), "--mode", "refined", "--no-progress", "--json", str(out / "eval_refined.json")])
    run([exe, "eval", str(sample), "--mode", "paper", "--no-progress", "--json", str(out / "eval_paper.json")])

    # One frame of a recording, with the pose and toe its label gives.
    ds = json.loads((sample / "dataset.json").read_text())
    s = next(s for s in ds["samples"] if s["label"]["obstacle"] and s["label"]["in_view"])
    pose = out / "pose.json"
    pose.write_text(json.dumps({"T_world_camera": s["T_world_camera"]}))
    toe = ",".join(f"{v:.4f}" for v in s["toe_m"])
    lab = s["label"]
    print(f"\nsample {s['id']}: label {lab['task']}, box {lab['height_m'] * 100:.1f} cm high, "
          f"front {lab['front_distance_m'] * 100:.1f} cm from the toe")
    run([exe, "estimate", str(sample / s["recording"]), "--frame", str(s["frame"]), "--pose", str(pose),
         "--toe", toe, "--foot-y", str(s.get("foot_y_m", 0.0)), "--mode", "refined",
         "--json", str(out / "estimate.json")])

    run([exe, "simulate", "--preset", "quick", "--perception", "camera", "--seed", "3",
         "--json", str(out / "simulate_quick.json")])
    run([exe, "view", "--simulate", "--task", "step-over", "--height-m", "0.16", "--distance-m", "0.45",
         "--save", str(out / "step_over.rrd")])
    print(f"\nDone. Outputs in {out}. Open the swing in the viewer: {Path(exe).with_name('rerun')} {out / 'step_over.rrd'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
