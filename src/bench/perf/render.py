"""The targets bench.perf checks, and the Markdown of a report (perf.md)."""

from __future__ import annotations

from bench.perf.workloads import SIZES

TARGETS = {  # (description, comparison, value)
    "prednet_kitti_peak_fraction": ("PredNet KITTI fp32 >= 80% of the fp32 matmul peak measured between its steps", ">=", 0.80),
    "prednet_kitti_rss_gb": ("PredNet KITTI fp32 peak RSS <= 3.25 GB", "<=", 3.25),
    "prednet_port_over_the_port": ("PredNet at the port's config >= 2x the port's speed (--port, steps in turn)", ">=", 2.0),
    "seq_len_40_over_10": ("seq_len 40 step <= 4.4x seq_len 10", "<=", 4.4),
    "mlflow_share": ("MLflow logging < 5% of a default run", "<", 0.05),
    "sweep_speedup": ("4-job sweep n_jobs=2 >= 1.6x faster than n_jobs=1", ">=", 1.6),
    "concurrent_throughput": ("2 and 4 runs started together keep >= 90% of their throughput in sequence", ">=", 0.9),
}


def measured(report: dict) -> dict[str, float]:
    values = {}
    steps = {(row["model"], row["size"], row["precision"]): row for row in report.get("train_step", [])}
    if ("prednet", "kitti", "32-true") in steps:
        values["prednet_kitti_peak_fraction"] = steps["prednet", "kitti", "32-true"]["peak_fraction"]
    memory = {(row["model"], row["size"], row["precision"]): row for row in report.get("memory", [])}
    if ("prednet", "kitti", "32-true") in memory:
        values["prednet_kitti_rss_gb"] = memory["prednet", "kitti", "32-true"]["rss_children_gb"]
    if "port" in report:
        values["prednet_port_over_the_port"] = report["port"]["ratio"]
    lengths = {row["seq_len"]: row["step_s"] for row in report.get("seq_len", [])}
    if 10 in lengths and 40 in lengths:
        values["seq_len_40_over_10"] = lengths[40] / lengths[10]
    if "harness" in report:
        values["mlflow_share"] = report["harness"]["groups"]["mlflow"]
    if "sweep_speedup" in report:
        values["sweep_speedup"] = report["sweep_speedup"]
    together = [row["throughput"] for row in report.get("concurrency", []) if row["runs"] > 1 and row["threads"] == "shared"]
    if together:
        values["concurrent_throughput"] = min(together)
    return values


def evaluate_targets(report: dict) -> list[dict]:
    values, results = measured(report), []
    for key, (text, op, target) in TARGETS.items():
        if key not in values:
            results.append({"target": key, "description": text, "value": None, "met": None})
            continue
        value = values[key]
        met = {">=": value >= target, "<=": value <= target, "<": value < target}[op]
        # How far from the target, as a fraction of it (positive: better than needed).
        margin = (value - target) / target if op == ">=" else (target - value) / target
        results.append({"target": key, "description": text, "value": value, "goal": f"{op} {target:g}", "met": met, "margin": margin})
    return results


def load_range(row: dict) -> str:
    return f"{row['load_start']:.2f}-{row['load_end']:.2f}"


def header(report: dict) -> list[str]:
    meta = report["meta"]
    bf16 = meta["bf16"]
    lines = [
        "# bench.perf",
        "",
        f"{meta['started']}; {meta['cpu']} ({meta['cores']} cores), torch {meta['torch']} ({meta['torch_threads']} threads), "
        f"python {meta['python']}. 1-minute load average: {meta['load_start']:.2f} at start, {meta['load_end']:.2f} at end. "
        f"Took {meta['duration_s']:.0f} s. Command: `{meta['command']}`",
        "",
        f"bf16: {'native' if bf16['native'] else 'NOT native (no AMX, no AVX512-BF16: oneDNN converts to fp32)'} on this CPU "
        f"(flags: {', '.join(bf16['flags']) or 'none of amx_bf16, amx_tile, avx512_bf16, avx512f'}).",
        "",
        "Medians of individually timed steps after warm-up (best: the fastest step); CPU/wall is the process CPU time "
        "per step over its wall time (about the thread count when the step had the cores to itself). `32-true` and "
        "`bf16-mixed` are lightning.Trainer's precisions: bf16-mixed runs the forward under torch.autocast(bfloat16).",
        "",
    ]
    if max(meta["load_start"], meta["load_end"]) > meta["cores"]:
        lines += [
            f"**The load average exceeded the {meta['cores']} cores.** Neighbours' work slows every row, and steps "
            "with many small operations on more than one thread the most. Compare such rows only with rows measured "
            "under a similar load, or rerun with `--threads 1` and compare CPU s/step.",
            "",
        ]
    batch = f" Batch {meta['batch']} at every size (--batch)." if meta.get("batch") else ""
    lines += ["Sizes: " + "; ".join(f"`{name}`: {spec['about']}" for name, spec in SIZES.items() if name in meta["sizes"]) + "." + batch, ""]
    return lines


def peaks_table(report: dict) -> list[str]:
    peaks = report.get("matmul_peak", [])
    if not peaks:
        return []
    lines = [
        f"## Matmul peak ({peaks[0]['n']}^3 torch.mm)",
        "",
        f"Measured at the moments each workload ran: {peaks[0]['per_gap']} products in every gap between its timed steps, "
        "or, for a step shorter than ten products (which each product would find with cold caches), before and after its timed block. A step's share "
        "of the peak (% of peak in the tables) is its GFLOP/s over the median of the products on either side of it, in its "
        "own dtype; the row's share is the median over its steps. Below, each workload's products together.",
        "",
        "| with | dtype | products | median GFLOP/s | quartiles | min-max | load |",
        "| --- | --- | --- | ---: | --- | --- | ---: |",
    ]
    for p in peaks:
        where = "between steps" if p["between_steps"] else "around the block"
        lines.append(
            f"| {p['with']} | {p['dtype']} | {p['samples']}, {where} | {p['gflop_per_s']:.1f} | {p['q1']:.1f}-{p['q3']:.1f} | "
            f"{p['min']:.1f}-{p['max']:.1f} | {p['load']:.2f} |"
        )
    return lines + [""]


def steps_table(report: dict) -> list[str]:
    rows = report.get("train_step", [])
    if not rows:
        return []
    lines = [
        "## Training step (forward + backward + Adam)",
        "",
        "| model | size | precision | batch x T | s/step | best s/step | seq/s | GFLOP/step | GFLOP/s | % of peak | CPU s/step | CPU/wall | load |",
        "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['size']} | {r['precision']} | {r['batch']} x {r['seq_len']} | {r['step_s']:.4g} | {r['step_min_s']:.4g} | "
            f"{r['seq_per_s']:.4g} | {r['gflop_per_step']:.3g} | {r['gflop_per_s']:.3g} | {r['peak_fraction']:.0%} | {r['cpu_s']:.4g} | "
            f"{r['cpu_per_wall']:.2f} | {load_range(r)} |"
        )
    by_key = {(r["model"], r["size"], r["precision"]): r for r in rows}
    pairs = [(key[:2], r, by_key[(*key[:2], "bf16-mixed")]) for key, r in by_key.items() if key[2] == "32-true" and (*key[:2], "bf16-mixed") in by_key]
    if pairs:
        emulated = not report["meta"]["bf16"]["native"]  # no AMX, no AVX512-BF16: oneDNN emulates it
        bf16 = "bf16 (emulated) s/step" if emulated else "bf16 s/step"
        lines += ["", "bf16-mixed against 32-true, side by side (a speed-up below 1 is what bf16 costs"
                  + ("; this CPU has no native bf16, so the bf16 column is fp32 arithmetic plus conversions" if emulated else "") + "):", "",
                  f"| model | size | fp32 s/step | {bf16} | speed-up |", "| --- | --- | ---: | ---: | ---: |"]  # fmt: skip
        for (model, size), fp32, bf16 in pairs:
            lines.append(f"| {model} | {size} | {fp32['step_s']:.4g} | {bf16['step_s']:.4g} | {fp32['step_s'] / bf16['step_s']:.2f}x |")
    return lines + [""]


def scaling_table(report: dict, key: str, setting: str, title: str) -> list[str]:
    rows = report.get(key, [])
    if not rows:
        return []
    lines = [f"## {title}", "", f"| {setting} | s/step | x {setting}={rows[0][setting]} | linear | GFLOP/step | x FLOPs | GFLOP/s | % of peak | CPU s/step | load |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r[setting]} | {r['step_s']:.4g} | {r['relative']:.2f} | {r['linear_relative']:.0f} | {r['gflop_per_step']:.3g} | "
            f"{r['flop_relative']:.2f} | {r['gflop_per_s']:.3g} | {r['peak_fraction']:.0%} | {r['cpu_s']:.4g} | {load_range(r)} |"
        )
    return lines + [""]


def port_table(report: dict) -> list[str]:
    if "port" not in report:
        return []
    p = report["port"]
    return [
        "## The port side by side (zcrwind/PredNet_pytorch, `--port`)",
        "",
        f"PredNet at the port's config, fp32, batch {p['batch']} x T {p['seq_len']}: a step of the port, then one of bench "
        f"(the order alternating), {p['repeats']} pairs after 3 warm-up pairs, in one process. Parameters: port "
        f"{p['port_params']}, bench {p['bench_params']}.",
        "",
        "| port s/step | bench s/step | port / bench, median of the pairs |",
        "| ---: | ---: | ---: |",
        f"| {p['port_step_s']:.4g} | {p['bench_step_s']:.4g} | {p['ratio']:.3g}x |",
        "",
    ]


def generation_table(report: dict) -> list[str]:
    rows = report.get("generation", [])
    if not rows:
        return []
    lines = ["## World generation (counterfactual probes included)", "", "| world | frame | workers | episodes x frames | seconds | frames/s | load |",
             "| --- | --- | ---: | --- | ---: | ---: | --- |"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['world']} | {r['frame']} | {r['workers']} | {r['episodes']} x {r['episode_length']} | {r['seconds']:.3g} | {r['frames_per_s']:.4g} | {load_range(r)} |")
    return lines + [""]


def harness_tables(report: dict) -> list[str]:
    lines = []
    if "harness" in report:
        h = report["harness"]
        lines += [
            "## Harness overhead",
            "",
            f"`python -m bench {' '.join(h['overrides'])}`: {h['wall_s']:.1f} s wall (load {load_range(h)}); "
            "time attributed to the innermost instrumented call.",
            "",
            "| part | seconds | share |",
            "| --- | ---: | ---: |",
        ]
        for key, value in sorted(h["seconds"].items(), key=lambda item: -item[1]):
            lines.append(f"| {key} | {value:.2f} | {h['shares'][key]:.1%} |")
        g, m = h["groups"], h["default_run_model"]
        lines += [
            "",
            f"MLflow {g['mlflow']:.1%}, data {g['data']:.1%} (generation and batches), evaluation {g['evaluation']:.1%} "
            f"(validation and test), training {g['training']:.1%}, checkpoints {g['checkpoints']:.1%}, startup {g['startup']:.1%} "
            f"(imports, and {h['seconds']['db_create']:.1f} s to create a new mlflow.db). Modelled for the full "
            f"{m['epochs']}-epoch default run: {m['wall_s']:.0f} s, MLflow {m['mlflow_share']:.1%} ({m['note']}).",
            "",
        ]
    if report.get("sweep"):
        lines += ["## 4-job sweep (joblib launcher, threads=1)", "", "| n_jobs | wall s | finished | load |", "| ---: | ---: | ---: | --- |"]
        for r in report["sweep"]:
            lines.append(f"| {r['n_jobs']} | {r['wall_s']:.1f} | {r['finished']}/4 | {load_range(r)} |")
        if "sweep_speedup" in report:
            lines.append(f"\nspeed-up n_jobs=2 over n_jobs=1: {report['sweep_speedup']:.2f}x")
        lines.append("")
    if report.get("concurrency"):
        shown = [o for o in report["concurrency"][0]["overrides"] if not o.startswith(("trainer.enable_progress_bar", "threads="))]
        lines += ["## Runs started together (`python -m bench " + " ".join(shown) + " seed=N`, seeds 0..N-1)", "",
                  "| runs | threads | in sequence s | together s | throughput kept | finished | load |", "| ---: | --- | ---: | ---: | ---: | ---: | --- |"]  # fmt: skip
        for r in report["concurrency"]:
            lines.append(f"| {r['runs']} | {r['threads']} | {r['sequence_s']:.1f} | {r['together_s']:.1f} | {r['throughput']:.0%} | {r['finished']}/{r['expected']} | {load_range(r)} |")
        lines += ["", "`shared`: each run takes torch's default threads divided by the bench runs on the machine (bench.run.cores).", ""]
    return lines


def memory_table(report: dict) -> list[str]:
    if not report.get("memory"):
        return []
    lines = [
        "## Peak RSS of training (subprocess)", "",
        "RUSAGE_CHILDREN of a launcher that runs only the training; VmHWM as the training process saw it. "
        "GB = 10^9 bytes; both include Python and torch (about 0.3 GB).", "",
        "| model | size | precision | peak RSS GB | VmHWM GB |", "| --- | --- | --- | ---: | ---: |",
    ]  # fmt: skip
    for r in report["memory"]:
        lines.append(f"| {r['model']} | {r['size']} | {r['precision']} | {r['rss_children_gb']:.3g} | {r['rss_self_gb']:.3g} |")
    return lines + [""]


def targets_table(report: dict) -> list[str]:
    lines = []
    for section, error in report.get("errors", {}).items():
        lines += [f"**{section} failed**: `{error.splitlines()[0] if error else ''}` (full text in the JSON)", ""]
    if report.get("targets"):
        lines += ["## Targets", "", "| target | value | met | margin |", "| --- | ---: | --- | ---: |"]
        for t in report["targets"]:
            if t["value"] is None:
                lines.append(f"| {t['description']} | not measured | | |")
            else:
                lines.append(f"| {t['description']} | {t['value']:.4g} | {'yes' if t['met'] else 'NO'} | {t['margin']:+.0%} |")
        lines.append("")
    return lines


def markdown(report: dict) -> str:
    return "\n".join(
        header(report) + peaks_table(report) + steps_table(report) + port_table(report)
        + scaling_table(report, "afa_num_gu", "num_gu", "AFA-PredNet against num_gu (harness size, 16 channels per unit)")
        + scaling_table(report, "seq_len", "seq_len", "PredNet against seq_len (harness size)")
        + generation_table(report) + harness_tables(report) + memory_table(report) + targets_table(report)
    )  # fmt: skip
