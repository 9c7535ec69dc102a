"""The report renders from a small result file: tables in the paper's shapes and the PNGs."""

from __future__ import annotations

import json
import re

import pytest
from test_harness_run import fake_config

from evaluation.harness.aggregate import load_run
from evaluation.harness.report import headline_table, write_report
from evaluation.harness.results import ResultsError, ResultStore, write_jsonl
from evaluation.harness.shard import run_eval

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    cfg = fake_config(
        decorruptors=("none", "test_harness_fakes:Darken"),
        corruptions=("clean", "fog", "gaussian_noise"),
        num_episodes=3,
        clean_num_episodes=3,
    )
    run_eval(cfg, d, progress=False)
    return d


def test_report_writes_tables_and_figures(run_dir):
    report = write_report(run_dir)
    text = report.read_text()
    for heading in (
        "## 1. Unwrapped agent",
        "## 2. Methods x corruptions",
        "## 3. Warp error",
        "## 4. Latency",
        "## 5. Clean-condition cost",
        "## 6. Unparsable",
    ):
        assert heading in text
    assert "Recovery ratio (SR_dec - SR_cor) / (SR_clean - SR_cor) per corruption" in text
    figures = report.parent / "figures"
    names = {p.name for p in figures.glob("*.png")}
    assert {"sr_bars.png", "warp_bars.png", "trajectories.png", "strip_fog_3.png"} <= names
    for p in figures.glob("*.png"):
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 2000
        assert f"figures/{p.name}" in text
    # the numbers in the tables are the aggregated ones
    summaries = load_run(run_dir)
    agent = next(iter(summaries))[0]
    clean_sr = summaries[(agent, "none", "clean", 0)].metrics["success"].mean
    row = next(line for line in text.splitlines() if line.startswith("| SR |"))
    assert row.split("|")[2].strip().startswith(f"{100 * clean_sr:.1f}")
    summary = json.loads((report.parent / "summary.json").read_text())
    assert summary[f"{agent}|none|fog|3"]["n"] == 3


def test_methods_table_has_average_and_recovery(run_dir):
    table = headline_table(run_dir)
    header = table.splitlines()[0]
    assert "Fog" in header and "Gauss." in header and "Avg." in header and "Recovery" in header
    darken_sr = next(line for line in table.splitlines() if "Darken" in line)
    cells = [c.strip() for c in darken_sr.strip("|").split("|")]
    recovery = cells[-1]
    # "n/a" where corruption took nothing away, else the matched-episode ratio and its
    # bootstrap interval (bounds unbounded where resamples lose the gap)
    bound = r"(-?inf|-?\d+\.\d\d)"
    ratio = rf"-?\d+\.\d\d( \[{bound}, {bound}\])?"
    assert recovery == "—" or recovery.startswith("n/a") or re.fullmatch(ratio, recovery)


def test_report_refuses_incomplete_results(tmp_path, run_dir):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    records = ResultStore(broken).records()
    for f in ResultStore(broken).files():
        f.unlink()
    write_jsonl(ResultStore(broken).part_path("x"), records[:-1])
    with pytest.raises(ResultsError, match="planned episode"):
        write_report(broken)


def test_report_with_several_severities_and_seeds(tmp_path):
    cfg = fake_config(
        decorruptors=("none", "identity"),
        corruptions=("clean", "fog"),
        severities=(1, 3),
        seeds=(0, 1),
        num_episodes=2,
        clean_num_episodes=2,
    )
    run_eval(cfg, tmp_path, progress=False)
    text = write_report(tmp_path).read_text()
    header = next(line for line in text.splitlines() if line.startswith("| Metric |"))
    assert "Fog@1" in header and "Fog@3" in header
    summaries = load_run(tmp_path)
    assert all(s.n == 4 for s in summaries.values())  # 2 episodes x 2 seeds pooled


def test_report_header_names_every_code_version_of_a_resumed_run():
    from evaluation.harness.report import _code_line

    first = {"commit": "aaa", "dirty": False}
    manifest = {"code": first, "invocations": [{"code": first, "workers": 1}]}
    assert _code_line(manifest) == "code aaa"
    manifest["invocations"].append(
        {"code": {"commit": "bbb", "dirty": True}, "allow_code_change": True, "workers": 1}
    )
    line = _code_line(manifest)
    assert line.startswith("code aaa, resumed with code bbb (uncommitted changes)")
    assert "--allow-code-change" in line
