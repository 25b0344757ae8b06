"""The documents a user reads hold up: every relative link and file path in the README, docs/ and
reports/README.md resolves, the README stays a front door (README_LINES), reports/README.md lists
every committed report and none holds an interval below zero, and docs/contract.md names every key
the configs compose."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from bench.config.paths import config_dir
from bench.report.scales import NOT_ERRORS

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", ROOT / "reports" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# The README says what the harness is, how to set it up and run it, and what it shows; the rest is
# in docs/, one page per subject, each linked from it.
README_LINES = 300
LINK = re.compile(r"\]\(([^)\s]+)\)")
# A path in backticks under one of the repository's own folders, e.g. `conf/trainer/default.yaml`
# (not a placeholder such as `reports/<sweep_id>/` or `reports/perf/NAME.json`, nor a glob).
PATH = re.compile(r"`((?:conf|src|tests|docs|reports|\.ci)/[\w./-]*)`")


def anchors(document: Path) -> set[str]:
    """GitHub's anchors of a Markdown file's headings: lower case, punctuation dropped, spaces to -."""
    headings = re.findall(r"^#+ (.+)$", document.read_text(), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-") for heading in headings}


@pytest.mark.parametrize("document", DOCUMENTS, ids=lambda path: str(path.relative_to(ROOT)))
def test_every_relative_link_and_path_resolves(document):
    broken = []
    text = document.read_text()
    for target in LINK.findall(text):
        if re.match(r"^[a-z]+://|^mailto:", target):
            continue
        file, _, anchor = target.partition("#")
        path = (document.parent / file).resolve() if file else document
        if not path.exists():
            broken.append(f"link {target}: no {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            broken.append(f"link {target}: {path.name} has no heading #{anchor}")
    for reference in PATH.findall(text):
        if not re.search(r"[A-Z]{2,}", reference) and not (ROOT / reference).exists():  # NAME, ID: a placeholder
            broken.append(f"path `{reference}` does not exist")
    assert not broken, "\n".join(broken)


def test_the_readme_is_a_front_door():
    lines = (ROOT / "README.md").read_text().count("\n")
    assert lines <= README_LINES, f"README.md has {lines} lines: move a subject's details to its page under docs/"
    linked = set(re.findall(r"\]\(docs/([\w.]+\.md)\)", (ROOT / "README.md").read_text()))
    assert linked == {path.name for path in (ROOT / "docs").glob("*.md")}, "every page of docs/ is linked from the README"


REPORTS = ROOT / "reports"
NUMBER = r"-?\d{1,3}(?:,\d{3})+(?:\.\d+)?|-?\d+(?:\.\d+)?(?:e[-+]?\d+)?"  # 2,052 as well as 1.4e-14


def test_reports_readme_lists_every_report_folder():
    """Each row of reports/README.md's tables names one folder, with its question, commit, seeds,
    convergence and command; every folder of reports/ (and of reports/parts/) has its row."""
    text = (REPORTS / "README.md").read_text()
    rows = re.findall(r"^\| \[`([\w./-]+)/`\]\((?:parts/)?[\w./-]+\)(?: \|[^|\n]*){5} \|$", text, flags=re.M)
    listed = sorted(rows)
    folders = sorted(p.name for p in REPORTS.iterdir() if p.is_dir() and p.name != "parts")
    parts = sorted(p.name for p in (REPORTS / "parts").iterdir() if p.is_dir()) if (REPORTS / "parts").is_dir() else []
    assert listed == sorted(folders + parts), "reports/README.md lists exactly the report folders, one row each with 6 columns"


@pytest.mark.parametrize("report", sorted(REPORTS.glob("**/report.md")), ids=lambda path: str(path.parent.relative_to(REPORTS)))
def test_no_committed_report_holds_an_interval_below_zero(report):
    """An error's interval is geometric, so never below zero; a mean ± half-width or a range that
    reaches below zero (the old format printed 51) is a figure a reader cannot use."""
    text = report.read_text()
    value = lambda text: float(text.replace(",", ""))  # noqa: E731
    below = [m.group(0) for m in re.finditer(rf"({NUMBER}) ± ({NUMBER})", text) if value(m.group(1)) - value(m.group(2)) < 0]
    below += [m.group(0) for m in re.finditer(rf"\(({NUMBER})–({NUMBER})\)", text) if value(m.group(1)) < 0]
    assert not below, f"intervals below zero: {below[:5]}"


@pytest.mark.parametrize("summary", sorted(REPORTS.glob("**/summary.csv")), ids=lambda path: str(path.parent.relative_to(REPORTS)))
def test_no_committed_error_interval_passes_one(summary):
    """An error of pixels in [0, 1] is at most 1: an interval that ends past it (test/mse
    0.0001826 (1.28e-10–261) over two seeds) claims values no model can have."""
    table = pd.read_csv(summary)
    errors = [name for name in table.columns if name.endswith("_high") and name.removesuffix("_high") not in NOT_ERRORS]
    above = [(row.configuration, name, row[name]) for name in errors for _, row in table.iterrows() if row[name] > 1]
    assert not above, f"error intervals past 1: {above[:5]}"


def composed_keys() -> set[str]:
    """Every leaf key of the config, for each model and world (trainer.* comes from Lightning)."""
    keys: set[str] = set()

    def leaves(node, prefix: str = "") -> None:
        for key, value in node.items():
            if not str(key).startswith("_"):
                (leaves(value, f"{prefix}{key}.") if OmegaConf.is_dict(value) else keys.add(f"{prefix}{key}"))

    groups = {group: sorted(path.stem for path in (Path(config_dir()) / group).glob("*.yaml")) for group in ("model", "data")}
    for model in groups["model"]:
        for data in groups["data"]:
            with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
                leaves(compose(config_name="config", overrides=[f"model={model}", f"data={data}"]))
    return keys


def test_the_contract_names_every_config_key():
    """A key is named in backticks, itself or a prefix of it (`data.num_sequences` names
    data.num_sequences.train), or by its group's wildcard (`trainer.*`)."""
    named = set(re.findall(r"`([\w.*]+)`", (ROOT / "docs" / "contract.md").read_text()))

    def covered(key: str) -> bool:
        parts = key.split(".")
        prefixes = {".".join(parts[:n]) for n in range(min(2, len(parts)), len(parts) + 1)}  # `data` alone names no key
        return bool(prefixes & named) or f"{parts[0]}.*" in named

    missing = sorted(key for key in composed_keys() if not covered(key))
    assert not missing, f"docs/contract.md does not name: {', '.join(missing)}"
