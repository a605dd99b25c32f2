"""`stepsight make-dataset` and `stepsight eval` end to end (synthetic data, tiny recordings)."""

import argparse
import json

import pytest

from perception.cli import CommandError
from perception.commands import eval as eval_cmd
from perception.commands import make_dataset as make_cmd


def _run(argv):
    parser = argparse.ArgumentParser(prog="stepsight")
    sub = parser.add_subparsers(dest="command")
    make_cmd.register(sub)
    eval_cmd.register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


def test_make_then_eval_with_json(tmp_path, capsys):
    out = tmp_path / "d"
    assert _run(["make-dataset", str(out), "--preset", "paper", "--n", "4", "--seed", "5", "--frames", "2",
                 "--resolution", "424x240", "--no-progress"]) == 0
    assert "4 synthetic samples" in capsys.readouterr().out
    with pytest.raises(CommandError, match="exists .*--force"):
        _run(["make-dataset", str(out), "--n", "4", "--no-progress"])
    report_path = tmp_path / "r.json"
    assert _run(["eval", str(out), "--mode", "paper", "--json", str(report_path), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "SYNTHETIC" in text and "mode paper, pose gt" in text and "throughput" in text
    rep = json.loads(report_path.read_text())
    for key in ("n_samples", "detection_rate", "false_obstacle_rate", "height_mae_m", "height_max_abs_m",
                "distance_mae_m", "distance_max_abs_m", "invalid", "bins"):
        assert key in rep
    assert rep["n_samples"] == 4 and rep["mode"] == "paper"
    for b in rep["bins"]:
        assert {"task", "height_bin", "distance_bin", "detection_rate", "height_mae_m"} <= set(b)


def test_eval_goes_on_past_a_corrupt_recording(tmp_path, capsys):
    out = tmp_path / "d"
    _run(["make-dataset", str(out), "--n", "4", "--seed", "2", "--frames", "2", "--samples-per-recording", "1",
          "--resolution", "424x240", "--format", "bag", "--no-progress"])
    doc = json.loads((out / "dataset.json").read_text())
    victim = out / doc["samples"][1]["recording"]
    victim.write_bytes(victim.read_bytes()[:2000])
    assert _run(["eval", str(out), "--jobs", "2", "--json", str(tmp_path / "r.json"), "--no-progress"]) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["n_samples"] == 4 and rep["n_evaluated"] == 3
    assert [i["id"] for i in rep["invalid"]] == [doc["samples"][1]["id"]]
    assert rep["invalid"][0]["reason"].startswith("recording_unreadable")
    assert "recording_unreadable x1" in capsys.readouterr().out


def test_bad_resolution_is_a_user_error(tmp_path):
    with pytest.raises(CommandError, match="--resolution"):
        _run(["make-dataset", str(tmp_path / "x"), "--n", "1", "--resolution", "big"])
    with pytest.raises(ValueError, match="D435 depth mode"):
        _run(["make-dataset", str(tmp_path / "x"), "--n", "1", "--resolution", "100x100"])
