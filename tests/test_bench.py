"""``stepsight bench`` runs and reports its figures (a benchmark: nothing here asserts a speed)."""

import json
from importlib.metadata import EntryPoint

import pytest

from perception.cli import main


def demo_benchmark(quick=False):
    return {"quick": quick, "ticks_per_s": 1000.0}


def broken_benchmark():
    raise RuntimeError("no hardware")


@pytest.fixture
def registered(monkeypatch):
    import perception.cli
    from importlib import metadata

    eps = [EntryPoint(name="demo", value="test_bench:demo_benchmark", group="stepsight.benchmarks"),
           EntryPoint(name="broken", value="test_bench:broken_benchmark", group="stepsight.benchmarks")]
    real = metadata.entry_points

    def fake(group=None, **kw):
        if group == "stepsight.benchmarks":
            return eps
        if group == "stepsight.commands":
            return []  # other packages' subcommands are not under test here
        return real(group=group, **kw)

    monkeypatch.setattr(metadata, "entry_points", fake)
    monkeypatch.setattr(perception.cli, "entry_points", lambda group: [])


def test_bench_writes_the_figures_and_runs_registered_benchmarks(tmp_path, registered, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--scenes", "2", "--repeats", "2", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for key in ("pipeline_median_ms", "pipeline_p99_ms", "reference_median_ms", "speedup", "stages"):
        assert key in d
    assert d["synthetic"] is True and d["frames"] == 4  # 2 noise-free + the same with D435 noise
    assert d["pipeline_median_ms"] > 0 and d["reference_median_ms"] > 0
    assert d["speedup"] == pytest.approx(d["reference_median_ms"] / d["pipeline_median_ms"])
    assert {"select", "keypoints", "total"} <= set(d["stages"]["pipeline"])
    assert {"deproject", "keypoints", "total"} <= set(d["stages"]["reference"])
    assert set(d["accuracy_vs_reference_noise_free"]) == set(d["variants"])
    assert d["demo"] == {"quick": True, "ticks_per_s": 1000.0}
    assert d["broken"]["error"] == "RuntimeError: no hardware"
    text = capsys.readouterr().out
    assert "speed-up" in text and "demo benchmark" in text and "synthetic" in text


def test_bench_rejects_bad_counts(registered, capsys):
    assert main(["bench", "--repeats", "0"]) == 2
    assert "--repeats: expected >= 1" in capsys.readouterr().err
