"""bench.perf: the benchmark runs at a tiny size and writes valid JSON and Markdown (no time is asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from bench import perf


def test_quick_benchmark_writes_valid_json(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "bench.perf", "--quick", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((tmp_path / "perf.json").read_text())
    assert "errors" not in report, report.get("errors")

    meta = report["meta"]
    assert meta["cores"] >= 1 and meta["torch"] and meta["torch_threads"] >= 1
    for key in ("load_start", "load_end", "duration_s"):
        assert meta[key] >= 0
    assert report["matmul_peak"] and all(peak["gflop_per_s"] > 0 for peak in report["matmul_peak"])

    [step] = report["train_step"]  # --quick: one model at the minimal size
    assert (step["model"], step["size"], step["seq_len"]) == ("prednet", "minimal", 10)
    assert step["step_s"] > 0 and step["seq_per_s"] > 0 and step["gflop_per_step"] > 0 and step["peak_fraction"] > 0
    assert len(step["steps_s"]) == step["repeats"]
    assert [row["num_gu"] for row in report["afa_num_gu"]] == [1, 2]
    assert report["afa_num_gu"][0]["relative"] == 1.0
    assert [row["seq_len"] for row in report["seq_len"]] == [5, 10]
    assert report["seq_len"][0]["gflop_per_step"] < report["seq_len"][1]["gflop_per_step"]
    [memory] = report["memory"]  # measured in a subprocess
    assert 0 < memory["rss_self_gb"] and 0 < memory["rss_children_gb"] < 3  # GB, a tiny training
    assert [row["world"] for row in report["generation"]] == ["linetracer", "push"]
    assert all(row["frames_per_s"] > 0 for row in report["generation"])
    assert {target["target"] for target in report["targets"]} == set(perf.TARGETS)

    text = (tmp_path / "perf.md").read_text()
    assert "## Training step" in text and "## Targets" in text
    assert "Training step" in result.stdout  # the table is printed too


def test_unknown_model_is_refused():
    with pytest.raises(SystemExit) as error:
        perf.parse(["--models", "prednet,vit"])
    assert error.value.code == 2
