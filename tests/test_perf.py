"""bench.perf: the benchmark runs at a tiny size and writes valid JSON and Markdown (no time is
asserted), and it times the models the harness builds."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys

import pytest
import torch

from bench.run.app import prepare
from bench.perf import harness
from bench.perf.cli import main, parse
from bench.perf.render import TARGETS, markdown
from bench.perf.workloads import SIZES, Peak, build, size_config


def test_quick_benchmark_writes_valid_json(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "bench.perf", "--quick", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((tmp_path / "perf.json").read_text())
    assert "errors" not in report, report.get("errors")

    meta = report["meta"]
    assert meta["cores"] >= 1 and meta["torch"] and meta["torch_threads"] >= 1 and isinstance(meta["bf16"]["native"], bool)
    for key in ("load_start", "load_end", "duration_s"):
        assert meta[key] >= 0
    peaks = report["matmul_peak"]
    assert {peak["dtype"] for peak in peaks} == {"float32", "bfloat16"}
    assert all(peak["min"] <= peak["gflop_per_s"] <= peak["max"] for peak in peaks)

    fp32, bf16 = report["train_step"]  # --quick: one model at the port's size, in both precisions
    assert (fp32["model"], fp32["size"], fp32["seq_len"], fp32["precision"]) == ("prednet", "port", 10, "32-true")
    assert bf16["precision"] == "bf16-mixed" and bf16["gflop_per_step"] == fp32["gflop_per_step"]  # the same operations
    for step in (fp32, bf16):
        assert step["step_s"] > 0 and step["seq_per_s"] > 0 and step["gflop_per_step"] > 0 and step["peak_fraction"] > 0
        assert len(step["steps_s"]) == step["repeats"]
    assert [row["num_gu"] for row in report["afa_num_gu"]] == [1, 2]
    assert report["afa_num_gu"][0]["relative"] == 1.0 and all(row["peak_fraction"] > 0 for row in report["afa_num_gu"])
    assert [row["seq_len"] for row in report["seq_len"]] == [5, 10]
    assert report["seq_len"][0]["gflop_per_step"] < report["seq_len"][1]["gflop_per_step"]
    [memory] = report["memory"]  # measured in a subprocess
    assert 0 < memory["rss_self_gb"] and 0 < memory["rss_children_gb"] < 3  # GB, a tiny training
    assert [row["world"] for row in report["generation"]] == ["linetracer", "push"]
    assert all(row["frames_per_s"] > 0 for row in report["generation"])
    assert {target["target"] for target in report["targets"]} == set(TARGETS)

    text = (tmp_path / "perf.md").read_text()
    assert "## Training step" in text and "bf16-mixed against 32-true" in text and "## Targets" in text
    assert ("bf16 (emulated) s/step" in text) == (not meta["bf16"]["native"])  # this CPU's own
    emulated = markdown({**report, "meta": {**meta, "bf16": {"native": False, "flags": []}}})  # as on a CPU without AMX or AVX512-BF16
    assert "| fp32 s/step | bf16 (emulated) s/step |" in emulated and "this CPU has no native bf16" in emulated
    assert "Training step" in result.stdout  # the table is printed too


@pytest.mark.parametrize("model", ["prednet", "afa", "concat", "convlstm", "convlstm_concat", "predrnn", "predrnn_action", "simvp", "simvp_action"])
def test_harness_size_is_the_model_the_harness_builds(make_cfg, model):
    """perf's `harness` size is composed from conf/, not restated: the same parameters as `python -m bench model=NAME`."""
    _, harness_model = prepare(make_cfg([f"model={model}", "data.num_sequences={train: 32, val: 32, test: 32}"]))
    perf_model, _ = build(size_config(model, "harness"))
    assert sum(p.numel() for p in perf_model.parameters()) == sum(p.numel() for p in harness_model.parameters())
    if model in ("prednet", "concat"):  # the port's size differs from the harness default, and says so
        assert size_config(model, "port").model.r_stack_sizes == [16, 16] != list(size_config(model, "harness").model.r_stack_sizes)
    for size in SIZES:  # every size composes into a model that builds (3 and 4 layers need their own loss weights)
        cfg = size_config(model, size)
        built, _ = build(cfg)
        if "hid_S" in cfg.model:  # SimVP: the translator's blocks and the latent map's size
            assert len(built.blocks) == cfg.model.N_T and built.encode(torch.zeros(1, built.channels, cfg.data.height, cfg.data.width))[0].shape[-2] == cfg.data.height // 2 ** (cfg.model.N_S // 2)
        else:
            assert len(built.cells) == len(cfg.model.get("stack_sizes", cfg.model.get("hidden_sizes")))


def test_unknown_model_is_refused():
    with pytest.raises(SystemExit) as error:
        parse(["--models", "prednet,vit"])
    assert error.value.code == 2


def test_a_step_is_held_to_the_peak_of_its_own_moment():
    """A stretch when the whole machine runs at half speed halves a step and the products beside it
    alike: its share of the peak stays what it is (a peak taken once before would double it)."""
    peak = Peak(n=64, samples=1, dtype="float32")
    peak.gaps = [[200.0], [200.0], [100.0], [100.0]]  # the machine halves its speed after the first step
    assert peak.fractions([100.0, 60.0, 50.0], between=True) == [0.5, 0.4, 0.5]  # step 2 against the median of 200 and 100
    assert peak.fractions([100.0, 50.0], between=False) == [100.0 / 150.0, 50.0 / 150.0]  # a short step's block: first and last gaps
    summary = peak.summary(between=True)
    assert (summary["samples"], summary["min"], summary["max"], summary["gflop_per_s"]) == (4, 100.0, 200.0, 150.0)


FAKE_PORT = """
import torch
class PredNet(torch.nn.Module):  # the port's interface (zcrwind/PredNet_pytorch), not its model
    def __init__(self, stack_sizes, R_stack_sizes, A_filter_sizes, Ahat_filter_sizes, R_filter_sizes, output_mode, data_format, return_sequences):
        super().__init__()
        assert output_mode == "error" and len(A_filter_sizes) == len(stack_sizes) - 1
        self.conv = torch.nn.Conv2d(stack_sizes[0], len(stack_sizes), 3, padding=1)
    def get_initial_states(self, input_shape):
        return [torch.zeros(input_shape[0], 1)]
    def forward(self, frames, states):
        return [self.conv(frames[:, t]).mean(dim=(2, 3)) + states[0] for t in range(frames.shape[1])]
"""


def test_the_port_is_timed_in_turn_with_prednet_and_feeds_its_target(tmp_path):
    port = tmp_path / "port"
    port.mkdir()
    (port / "prednet.py").write_text(FAKE_PORT)
    report = main(["--sections", "port", "--port", str(port), "--repeats", "2", "--out", str(tmp_path)])
    row = report["port"]
    assert len(row["steps_s"]["port"]) == len(row["steps_s"]["bench"]) == 2 and (row["batch"], row["seq_len"]) == (32, 10)
    assert row["ratio"] == statistics.median(p / b for p, b in zip(row["steps_s"]["port"], row["steps_s"]["bench"]))  # pair by pair
    (target,) = [t for t in report["targets"] if t["target"] == "prednet_port_over_the_port"]
    assert target["value"] == row["ratio"]
    assert "## The port side by side" in (tmp_path / "perf.md").read_text()
    assert str(tmp_path) not in json.dumps(report) and "--port PORT_DIR" in report["meta"]["command"]  # no local path in a report
    assert "--out OUT_DIR" in report["meta"]["command"]
    empty = tmp_path / "empty"
    empty.mkdir()
    failed = main(["--sections", "port", "--port", str(empty), "--out", str(tmp_path)])
    assert "no prednet.py there" in failed["errors"]["port"]


def test_runs_started_together_are_timed_against_the_same_runs_in_sequence(tmp_path):
    """--quick: 2 tiny runs in sequence and together, for real; every run finishes, the row feeds
    the target and the table."""
    report = main(["--quick", "--sections", "concurrency", "--out", str(tmp_path)])
    (shared,) = report["concurrency"]
    assert (shared["runs"], shared["threads"], shared["finished"]) == (2, "shared", 4)
    assert shared["throughput"] == shared["sequence_s"] / shared["together_s"] > 0
    (target,) = [t for t in report["targets"] if t["target"] == "concurrent_throughput"]
    assert target["value"] == shared["throughput"]
    text = (tmp_path / "perf.md").read_text()
    assert "## Runs started together (`python -m bench model=afa trainer.max_steps=4 data.num_sequences=" in text and "| 2 | shared |" in text


def test_runs_at_fixed_threads_reuse_the_sequence_and_stay_out_of_the_target(tmp_path, monkeypatch):
    """--concurrency-fixed: each count is started together once more with threads=<torch's default>
    on every run, against the shared mode's sequence (a run alone takes torch's default either way);
    the target reads the shared rows only. The runs are stood in for: the real ones are above."""
    calls = []

    def runs_wall(count, together, overrides):
        calls.append((count, together, [o for o in overrides if o.startswith("threads=")]))
        return (10.0 * count if not together else 4.0 * count + len(calls)), count

    monkeypatch.setattr(harness, "runs_wall", runs_wall)
    report = main(["--quick", "--sections", "concurrency", "--concurrency", "1,2", "--concurrency-fixed", "--out", str(tmp_path)])
    fixed = f"threads={torch.get_num_threads()}"
    assert calls == [(1, False, []), (1, True, []), (1, True, [fixed]), (2, False, []), (2, True, []), (2, True, [fixed])]
    rows = report["concurrency"]
    assert [(row["runs"], row["threads"]) for row in rows] == [(1, "shared"), (1, fixed), (2, "shared"), (2, fixed)]
    assert rows[0]["sequence_s"] == rows[1]["sequence_s"] == 10.0 and rows[2]["sequence_s"] == rows[3]["sequence_s"] == 20.0
    assert [row["together_s"] for row in rows] == [6.0, 7.0, 13.0, 14.0] and all(row["finished"] == 2 * row["runs"] for row in rows)
    (target,) = [t for t in report["targets"] if t["target"] == "concurrent_throughput"]
    assert target["value"] == rows[2]["throughput"] == 20.0 / 13.0  # the shared row of more than one run
    assert f"| 2 | {fixed} |" in (tmp_path / "perf.md").read_text()


@pytest.mark.parametrize("groups, transposed", [(30, False), (1, False), (1, True)])
def test_a_convolutions_flops_count_its_groups(groups, transposed):
    """Forward and both gradients of a convolution each cost 2 x batch x positions x weight elements:
    torch's counter agrees for a dense one and counted a depthwise one's gradients 30x too high."""
    from bench.perf.workloads import flop_counter

    conv = (torch.nn.ConvTranspose2d if transposed else torch.nn.Conv2d)(30, 30, 3, padding=1, groups=groups)
    x = torch.rand(8, 30, 4, 6, requires_grad=True)
    with flop_counter() as counter:  # what count_flops counts a training step with
        conv(x).sum().backward()
    assert counter.get_total_flops() == 3 * 2 * 8 * 4 * 6 * conv.weight.numel()
