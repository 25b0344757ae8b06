"""A report's verdicts (bench.report): how each trained run ended, and the contrasts between
configurations, paired by seed (bench.report.stats), from which the report's sentences are written.

A contrast spec is 'A / B' (see `expand`); each is scored on CONTRAST_METRICS, and each metric's
contrasts are one family for Holm's correction.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from bench.report.stats import ERROR_RESOLUTION, Contrast, EpisodeContrast, ended_on_plateau, episode_contrast, holm, paired, rank_correlation
from bench.tracking.selection import column

HEADLINE = "test/mse"
BASELINE = "baseline/copylast_mse"  # copy-last on the same test batches, logged by every run
CONTRAST_METRICS = ["test/mse", "rollout/mse_closed", "cf/mse"]  # the headline metrics every contrast scores
SUCCESS = "control/success"  # bench.control's share of goals reached: contrasts pair its episodes (episode_contrast)
COPY_LAST = "copy-last"  # the reference in contrasts and tables
ALPHA = 0.05


def trained(runs: pd.DataFrame) -> pd.Series:
    """Runs that trained something (copy-last's evaluated_checkpoint is 'none (nothing to train)')."""
    return (runs.status == "FINISHED") & ~column(runs, "tags.evaluated_checkpoint").str.startswith("none")


def stopping(runs: pd.DataFrame, histories: pd.DataFrame) -> pd.Series:
    """How each trained run ended: its `stopping_reason` tag, or for a run logged before the tag
    existed, judged from how its val/loss curve ended under the early-stopping rule with its own
    train.patience and train.min_delta (else the defaults in conf/train/default.yaml): 'plateau
    (judged)' where its last validations did not improve, else 'budget (judged)'. Empty for runs that
    trained nothing or did not finish."""
    defaults = stopping_defaults()
    reasons = column(runs, "tags.stopping_reason").copy()
    for index in runs.index[trained(runs) & (reasons == "")]:
        run = runs.loc[index]
        patience = pd.to_numeric(run.get("params.train.patience"), errors="coerce")
        min_delta = pd.to_numeric(run.get("params.train.min_delta"), errors="coerce")
        patience = int(patience) if pd.notna(patience) else defaults[0]
        min_delta = float(min_delta) if pd.notna(min_delta) else defaults[1]
        losses = histories[(histories.run_id == run.run_id) & (histories.key == "val/loss")].sort_values("step").value
        reasons[index] = ("plateau" if ended_on_plateau(losses, patience, min_delta) else "budget") + " (judged)"
    return reasons.where(trained(runs), "")


def stopping_defaults() -> tuple[int, float]:
    """(patience, min_delta) of conf/train/default.yaml; patience null judges with 5 validations."""
    from omegaconf import OmegaConf

    from bench.config.paths import config_dir

    train = OmegaConf.load(Path(config_dir()) / "train" / "default.yaml")
    return int(train.patience or 5), float(train.min_delta)


def not_converged(runs: pd.DataFrame) -> list[str]:
    """'run_name (reason)' of every trained run that did not stop on a plateau."""
    trained_runs = runs[trained(runs)]
    ended = trained_runs[~trained_runs.stopping.str.startswith("plateau")]
    return [f"{run.run_name} ({run.stopping})" for run in ended.itertuples()]


def per_seed(runs: pd.DataFrame, metric: str) -> pd.Series:
    """One value per seed (its newest finished run), indexed by seed."""
    if f"metrics.{metric}" not in runs:
        return pd.Series(dtype=float)
    ordered = runs.sort_values("start_time")
    return ordered.groupby(pd.to_numeric(ordered["params.seed"]))[f"metrics.{metric}"].last().dropna()


def reference(finished: pd.DataFrame, label: str, metric: str) -> pd.Series:
    """Copy-last's values on the seeds of configuration `label`: its own runs' `baseline/...` (the
    same test batches) for test/mse and its subsets, else a copylast configuration's runs that share
    the configuration's data and other settings."""
    mine = finished[finished.configuration == label]
    if metric.startswith(HEADLINE) and f"metrics.{BASELINE}{metric.removeprefix(HEADLINE)}" in mine:
        return per_seed(mine, BASELINE + metric.removeprefix(HEADLINE))
    parts = [part for part in label.split(", ") if part not in set(finished.tags_model)]
    copy = finished[(finished.tags_model == "copylast") & finished.configuration.map(lambda other: all(part in other.split(", ") for part in parts))]
    copy = copy[copy.tags_data.isin(mine.tags_data)]
    return per_seed(copy, metric)


def expand(specs: list[str] | None, order: list[str], finished: pd.DataFrame) -> tuple[list[tuple[str, str]], list[str]]:
    """The (A, B) configuration pairs of the contrast specs, and the specs that matched nothing.

    A spec is 'A / B'. A and B are labels or parts of labels (a model name, 'num_gu=4'): 'afa /
    prednet' pairs every configuration with part afa with the one that has prednet in its place and
    the same other parts (in each precision of a sweep over precisions, say). '*' is every
    configuration other than B and copy-last; 'copy-last' is the reference. Without specs: every
    configuration against copy-last, then every pair."""
    present = [label for label in order if (finished.configuration == label).any()]
    trainable = [label for label in present if "copylast" not in label.split(", ")]
    if not specs:
        return [(label, COPY_LAST) for label in trainable] + [(a, b) for i, a in enumerate(trainable) for b in trainable[i + 1 :]], []
    pairs, unmatched = [], []
    for spec in specs:
        a, _, b = (side.strip() for side in spec.partition("/"))
        found = []
        for label in trainable if a == "*" else present:
            parts = label.split(", ")
            if a == "*":
                found += [(label, b)] if label != b and (b == COPY_LAST or b in present) and b not in parts else []
            elif a in parts:
                other = COPY_LAST if b == COPY_LAST else counterpart(parts, a, b, present, order)
                found += [(label, other)] if other == COPY_LAST or other in present else []
        pairs += [pair for pair in found if pair not in pairs]
        unmatched += [] if found else [spec]
    return pairs, unmatched


def counterpart(parts: list[str], a: str, b: str, present: list[str], asked: list[str]) -> str | None:
    """The configuration with part `b` in place of `a` and the label's other parts, but for those
    that follow a's place across the sweep (one value for each of its values): gu_ablation_matched
    sets r_stack_sizes by num_gu, so num_gu=1's counterpart at num_gu=2 has num_gu=2's channels.
    Whether a part follows is read from every configuration `asked` for, failed ones included: in a
    2 x 2 sweep whose other two cells failed, precision would seem to follow num_gu."""
    split = lambda labels: [label.split(", ") for label in labels if len(label.split(", ")) == len(parts)]  # noqa: E731 (a label's i-th part is the i-th swept key)
    rows, everything = split(present), split(asked)
    i = parts.index(a)
    follows = {j for j in range(len(parts)) if all(len({r[j] for r in everything if r[i] == q[i]}) == 1 for q in everything)}
    matches = [", ".join(r) for r in rows if r[i] == b and all(r[j] == parts[j] for j in range(len(parts)) if j not in follows)]
    return matches[0] if len(matches) == 1 else None


def contrasts(finished: pd.DataFrame, pairs: list[tuple[str, str]]) -> pd.DataFrame:
    """One row per contrast and metric: bench.report.stats.paired of A over B by seed, Holm-adjusted over
    the family of contrasts of that metric."""
    rows = []
    for metric in CONTRAST_METRICS:
        if f"metrics.{metric}" not in finished:
            continue
        scored = []
        for a, b in pairs:
            values_a = per_seed(finished[finished.configuration == a], metric)
            values_b = reference(finished, a, metric) if b == COPY_LAST else per_seed(finished[finished.configuration == b], metric)
            result = paired(values_a, values_b)
            if result.n:
                scored.append((a, b, result, unpaired(values_a, values_b)))
        for (a, b, result, left_out), adjusted in zip(scored, holm([result.p for _, _, result, _ in scored])):
            rows.append({"A": a, "B": b, "metric": metric, **vars(result), "holm": adjusted, "unpaired": left_out})
    return pd.DataFrame(rows, columns=["A", "B", "metric", *Contrast.__dataclass_fields__, "unpaired"])


def unscored(finished: pd.DataFrame, pairs: list[tuple[str, str]], table: pd.DataFrame) -> list[str]:
    """A line per set of headline metrics that some contrasts could not score, naming them: no seed
    has the metric on both sides (a world without counterfactuals, such as recorded data, has no
    cf/mse; a side whose runs failed)."""
    missing: dict[tuple[str, ...], list[str]] = {}
    for a, b in pairs:
        metrics = tuple(m for m in CONTRAST_METRICS if f"metrics.{m}" in finished and not ((table.A == a) & (table.B == b) & (table.metric == m)).any())
        if metrics:
            missing.setdefault(metrics, []).append(f"`{a}` / `{b}`")
    return [f"Not scored on {', '.join(metrics)}, which no seed has on both sides: {', '.join(names)}." for metrics, names in missing.items()]


def unpaired(a: pd.Series, b: pd.Series) -> str:
    """The seeds that `a` or `b` has but the other lacks, e.g. "4": a seed that failed on one side."""
    both = pd.concat([a.rename("a"), b.rename("b")], axis=1)
    return ", ".join(str(seed) for seed in sorted(both.index[both.isna().any(axis=1)]))


def seeds_text(row) -> str:
    """ "lower on 3 of 4 seeds" and, where some were not paired, which."""
    left_out = row.unpaired if isinstance(row.unpaired, str) else ""  # read back from a csv: NaN
    return f" ({'seeds' if ',' in left_out else 'seed'} {left_out} unpaired)" if left_out else ""


FLOORED = ("a_floored", "b_floored")  # contrasts.csv's counts of seeds whose error was taken at float32's resolution


def floored(row) -> tuple[int, int]:
    """A's and B's seeds whose error was below float32's resolution and taken at it (0 where a row,
    read back from the contrasts.csv of an older report, lacks the counts)."""
    counts = tuple(getattr(row, name, 0) for name in FLOORED)
    return tuple(int(count) if pd.notna(count) else 0 for count in counts)


def bound(row) -> str:
    """ "≤" where A's error was below float32's resolution on some seed and taken at it (its ratio is
    at most the one printed), "≥" where B's was, "" where neither (or both: no bound either way)."""
    a, b = floored(row)
    return "≤" if a and not b else "≥" if b and not a else ""


def floored_text(row) -> str:
    """Which side's error was below float32's resolution, on how many seeds, and what that makes of the ratio."""
    sides = [(name, count) for name, count in zip((row.A, row.B), floored(row)) if count]
    if not sides:
        return ""
    which = " and ".join(f"{name}'s on {count}" for name, count in sides)
    meaning = {"≤": "the ratio is an upper bound", "≥": "the ratio is a lower bound", "": "no bound either way"}[bound(row)]
    return f" (error below float32's resolution, taken at {ERROR_RESOLUTION:.2g}: {which} of {row.n} seeds; {meaning})"


def success_contrasts(finished: pd.DataFrame, pairs: list[tuple[str, str]], episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per contrast of two controlled configurations: bench.report.stats.episode_contrast of
    their models' control outcomes, paired by seed and episode (`episodes`: control_episodes.csv),
    Holm-adjusted over the pairs (copy-last has no control runs of its own here)."""
    scored = []
    model = episodes[episodes.planner == "model"] if len(episodes) else episodes
    for a, b in pairs:
        if b != COPY_LAST and len(model):
            result = episode_contrast(model[model.configuration == a], model[model.configuration == b])
            scored += [(a, b, result)] if result.episodes else []
    rows = [{"A": a, "B": b, **vars(result), "holm": adjusted} for (a, b, result), adjusted in zip(scored, holm([r.p for _, _, r in scored]))]
    return pd.DataFrame(rows, columns=["A", "B", *EpisodeContrast.__dataclass_fields__])


def success_lines(table: pd.DataFrame) -> list[str]:
    """One sentence per success contrast, from its table row alone."""
    lines = []
    for row in table.itertuples():
        verdict_text = f"**{row.A} {'higher' if row.difference > 0 else 'lower'}**" if row.holm < ALPHA else "no difference shown"
        lines.append(
            f"`{row.A}` / `{row.B}`: control/success {row.difference:+.3f} (95% CI {row.low:+.3f} to {row.high:+.3f}) over {row.episodes} paired "
            f"episodes of {row.seeds} seed{'s' if row.seeds != 1 else ''}; {row.a_only} reached by A alone, {row.b_only} by B alone; "
            f"Holm p = {row.holm:.2g}: {verdict_text}."
        )
    return lines


def blind_planners(episodes: pd.DataFrame) -> str | None:
    """A line naming the configurations whose every planning step tied (their model ignores the
    action: CEM scores every candidate the same and executes its first draw, which depends on the
    episode alone), where there are several: their outcomes are one measurement, not several."""
    model = episodes[episodes.planner == "model"] if len(episodes) else episodes
    if model.empty or "tied_steps" not in model:
        return None
    totals = model.groupby("configuration")[["tied_steps", "steps"]].sum()
    blind = [label for label, row in totals.iterrows() if row.steps > 0 and row.tied_steps == row.steps]
    if len(blind) < 2:
        return None
    return (f"{', '.join(f'`{label}`' for label in blind)} tied every candidate at every planning step (their models ignore the action), so CEM "
            "executed its first draw, the same for each of them in every episode: their control rows are one measurement, not several.")  # fmt: skip


def rank_line(summary: pd.DataFrame) -> str | None:
    """Spearman's rank correlation across configurations between the headline error and
    control/success (each configuration's centre over seeds), where at least 3 have both, with its
    permutation p (bench.report.stats.rank_correlation: exact over every ordering where they are few)."""
    both = summary[[f"{HEADLINE}_centre", f"{SUCCESS}_centre"]].dropna() if f"{SUCCESS}_centre" in summary else pd.DataFrame()
    if len(both) < 3:
        return None
    rho, p, how = rank_correlation(both.iloc[:, 0], both.iloc[:, 1])
    return (f"Across the {len(both)} controlled configurations, Spearman's rank correlation between {HEADLINE} and {SUCCESS} is "
            f"rho = {rho:.2f} (p = {p:.2g}, {how}; negative: a lower error goes with more goals reached).")  # fmt: skip


def verdict(row) -> str:
    if row.n < 2 or math.isnan(row.holm):
        return f"cannot tell with {row.n} paired seed{'s' if row.n != 1 else ''}"
    if row.holm < ALPHA:
        return f"**{row.A} {'lower' if row.ratio < 1 else 'higher'}**"
    return "no difference shown"


def contrast_lines(table: pd.DataFrame) -> list[str]:
    """One sentence per contrast, every metric in it, from the contrast table alone."""
    lines = []
    for (a, b), group in table.groupby(["A", "B"], sort=False):
        parts = []
        for row in group.itertuples():
            if math.isnan(row.holm):  # one paired seed: a ratio, nothing to test
                parts.append(f"{row.metric} ratio {bound(row)}{row.ratio:.3g}, lower on {row.a_lower} of {row.n}{seeds_text(row)}{floored_text(row)}: {verdict(row)}")
                continue
            interval_text = "" if math.isnan(row.low) else f", 95% CI {row.low:.3g}–{row.high:.3g}"
            parts.append(
                f"{row.metric} ratio {bound(row)}{row.ratio:.3g}{interval_text}, Holm p = {row.holm:.2g}, lower on {row.a_lower} of {row.n} seeds"
                f"{seeds_text(row)}{floored_text(row)}: {verdict(row)}"
            )
        lines.append(f"`{a}` / `{b}`: " + "; ".join(parts) + ".")
    return lines


def number(value: float) -> str:
    """A ratio or p as the tables print it: 3 digits, ∞, or — for none."""
    return "—" if math.isnan(value) else "∞" if value == math.inf else f"{value:.3g}" if value >= 0.001 or value == 0 else f"{value:.1e}"


def against(table: pd.DataFrame, other: pd.DataFrame) -> pd.DataFrame:
    """Each contrast of `table` beside the same contrast (A, B, metric) of `other`, the contrasts.csv
    of another report on the same question (the same study under another stopping rule: bench.extend):
    both ratios, the other's 95% CI, both verdicts, whether the verdict held and whether this ratio
    lies inside the other's interval (empty where the other has none: one paired seed there)."""
    both = table.merge(other, on=["A", "B", "metric"], suffixes=("", "_other"))
    theirs = both[["A", "B"]].assign(**{name: both[f"{name}_other"] for name in ("n", "ratio", "holm") + FLOORED if f"{name}_other" in both})
    verdicts, before = [verdict(row) for row in both.itertuples()], [verdict(row) for row in theirs.itertuples()]
    inside = [None if math.isnan(low) else bool(low <= ratio <= high) for ratio, low, high in zip(both.ratio, both.low_other, both.high_other)]
    return pd.DataFrame({
        "A": both.A, "B": both.B, "metric": both.metric, "bound": [bound(row) for row in both.itertuples()], "ratio": both.ratio,
        "n_other": both.n_other, "bound_other": [bound(row) for row in theirs.itertuples()], "ratio_other": both.ratio_other,
        "low_other": both.low_other, "high_other": both.high_other, "verdict": verdicts, "verdict_other": before,
        "verdict_held": [a == b for a, b in zip(verdicts, before)], "inside_other_ci": pd.Series(inside, dtype="boolean"),
    })  # fmt: skip


def other_interval(row) -> str:
    """The other report's ratio with its 95% CI, or why it has none."""
    if math.isnan(row.low_other):
        return f"{row.bound_other}{number(row.ratio_other)} (no CI: {row.n_other} paired seed{'s' if row.n_other != 1 else ''})"
    return f"{row.bound_other}{number(row.ratio_other)} ({number(row.low_other)}–{number(row.high_other)})"


def against_lines(compared: pd.DataFrame, name: str) -> list[str]:
    """What the comparison with another report says: how many verdicts held and ratios stayed inside
    its intervals, and each contrast that did not. Where it has no interval (one paired seed) a ratio
    is neither inside nor outside: those are counted apart, and named where the two ratios differ as
    the tables print them (3 digits)."""
    held, with_ci = int(compared.verdict_held.sum()), compared.inside_other_ci.notna()
    moved = ~with_ci & pd.Series([number(a) != number(b) for a, b in zip(compared.ratio, compared.ratio_other)], index=compared.index)
    text = f"{held} of {len(compared)} contrasts keep the verdict they have in `{name}`"
    if with_ci.any():
        text += f"; {int(compared.inside_other_ci[with_ci].sum())} of {int(with_ci.sum())} ratios lie inside its 95% CI"
    if not with_ci.all():
        text += f"; {int((~with_ci).sum())} have no CI there (one paired seed), and of those {int((~with_ci).sum() - moved.sum())} have the same ratio to 3 digits"
    lines = [text + "."]
    for row in compared[~compared.verdict_held | ~compared.inside_other_ci.fillna(True) | moved].itertuples():
        lines.append(f"`{row.A}` / `{row.B}`, {row.metric}: ratio {row.bound}{number(row.ratio)} here against {other_interval(row)} there; {row.verdict} here, {row.verdict_other} there.")
    return lines
