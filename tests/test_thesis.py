"""`twmr thesis` (chapter 5 regenerated) and the claims it tests: every item listed with a status, SMC metrics."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from twmr import cli
from twmr.report.thesis import STATUSES

#: Chapter 5 as printed: Figures 5.1-5.39 and Tables 5.1-5.4 (stated here, independently of twmr.report.thesis.ITEMS).
CHAPTER_5 = [f"Figure 5.{i}" for i in range(1, 40)] + [f"Table 5.{i}" for i in range(1, 5)]


@pytest.fixture(scope="module")
def quick_index(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("thesis")
    assert cli.main(["thesis", "--quick", "--out", str(out)]) == 0
    return out


def test_quick_index_lists_every_chapter_5_figure_and_table_with_a_status(quick_index: Path) -> None:
    doc = json.loads((quick_index / "thesis.json").read_text())
    listed = {item["number"]: item for item in doc["items"]}
    assert sorted(listed) == sorted(CHAPTER_5)
    for number, item in listed.items():
        assert item["status"] in STATUSES, number
        if item["status"] == "not produced":
            assert item["reason"], f"{number} is not produced and gives no reason"
        elif number.startswith("Figure"):
            assert item["figure"] and (quick_index / item["figure"]).is_file(), number
    md = (quick_index / "index.md").read_text()
    page = (quick_index / "index.html").read_text()
    for number, item in listed.items():
        # Every item has a heading with its number, caption and status in both renderings.
        assert re.search(rf"^### {re.escape(number)}: .* — \*{item['status']}\*$", md, re.M), number
        assert f">{number}: " in page, number


def test_index_puts_the_thesis_numbers_beside_ours(quick_index: Path) -> None:
    doc = json.loads((quick_index / "thesis.json").read_text())
    fig_5_14 = next(i for i in doc["items"] if i["number"] == "Figure 5.14")
    thesis_values = {n["thesis"] for n in fig_5_14["numbers"]}
    assert {"0.0891", "1.1848", "0.4073", "1.0359", "0.2471", "1.7914"} <= thesis_values
    page = (quick_index / "index.html").read_text()
    # The figure and its numbers table sit in one flex row.
    row = r'<div class="item( wide)?"><div class="fig"><a href="figures/fig-5-14\.png">.*?<div class="nums">'
    assert re.search(row, page)


def test_verdict_covers_every_thesis_scenario_with_three_answers(quick_index: Path) -> None:
    doc = json.loads((quick_index / "thesis.json").read_text())
    rows = {v["scenario"]: v for v in doc["verdict"]}
    assert len(rows) == 11
    for v in rows.values():
        for claim in ("reaching", "robust", "chattering"):
            assert re.match(r"(yes|no|n/a): ", v[claim]), (v["scenario"], claim, v[claim])
        assert v["reach_s"]["oismc"] == 0.0
        assert v["reach_s"]["smc"] is None or v["reach_s"]["smc"] > 0.0
    # Case 4 breaks its own eq. 4.45 bound (|xi| = 0.3 > eta - rho): the page says so.
    assert rows["case4-place"]["eta_bound"] == pytest.approx(0.4, rel=1e-6)
    assert "case4-place: eta = 0.2 is below the eq. 4.45 bound 0.4" in (quick_index / "index.md").read_text()


def test_simulate_json_reports_reaching_time_and_chattering_for_oismc_smc_and_lqr(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["simulate", "case3-matched", "--controller", "oismc", "smc", "lqr", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)["metrics"]
    assert list(metrics) == ["oismc", "smc", "lqr"]
    for name, m in metrics.items():
        assert m["chattering"] > 0 and m["reversals_per_s"] >= 0, name
    assert metrics["oismc"]["sliding"]["reaching_time_s"] == 0.0
    assert metrics["smc"]["sliding"]["reaching_time_s"] > 0.1
    assert metrics["smc"]["sliding"]["max_abs_after_reaching"] <= 0.00525
    assert metrics["lqr"]["sliding"] is None  # no sliding variable: no reaching phase to measure


def test_simulate_warns_when_the_scenario_breaks_its_own_eta_bound(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["simulate", "case4-place", "--duration", "1"]) == 0
    err = capsys.readouterr().err
    assert "twmr: warning: case4-place: eta = 0.2 is below the eq. 4.45 bound 0.4" in err


def test_simulate_sign_smoothing_runs_and_shows_its_chattering(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["simulate", "case3-matched", "--duration", "1", "--smoothing", "sign", "--controller", "oismc", "--json"]
    assert cli.main(argv) == 0
    continuous = json.loads(capsys.readouterr().out)["metrics"]["oismc"]
    assert cli.main([*argv, "--sample", "0.005"]) == 0
    sampled = json.loads(capsys.readouterr().out)["metrics"]["oismc"]
    assert continuous["reversals_per_s"] > 1000
    assert 100 < sampled["reversals_per_s"] <= 200


def test_simulate_plot_overlays_several_initial_states(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "fig5-18.png"
    argv = ["simulate", "case2-matched", "--duration", "2", "--x0=0.3,0,0.5,0,-0.2,0", "--x0=-0.3,0,-1,0,0.5,0"]
    assert cli.main([*argv, "--plot", str(png)]) == 0
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["simulate", "case3-matched", "--sample", "0.005", "--integrator", "adaptive"], "needs --integrator fixed"),
        (["simulate", "case3-matched", "--step", "0.02"], "larger than the output grid"),
        (["simulate", "case3-matched", "--sample", "0.0001"], "shorter than the integrator step"),
    ],
)
def test_bad_integrator_options_are_one_line_errors(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
