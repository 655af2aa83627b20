"""twmr montecarlo: uncertainty validation, the summary statistics, the sample file the HIL replays, the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from twmr.cli import main
from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.mirror.twin import TwinController
from twmr.report.mcjob import row_of, sample_toml
from twmr.report.montecarlo import McSpec, clopper_pearson, simulate_runs, summarise, validate, wilson
from twmr.sim.mcsample import BiasedSensors, load_sample
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import SampledLoop
from twmr.sim.uncertainty import load_uncertainty, parse_uncertainty


def test_wilson_and_clopper_pearson_bracket_the_estimate() -> None:
    lo, hi = wilson(80, 100)
    assert lo < 0.8 < hi and hi - lo == pytest.approx(0.1566, abs=2e-3)
    lo2, hi2 = clopper_pearson(80, 100)
    assert lo2 < lo and hi2 > hi  # the exact interval is the more conservative one
    assert wilson(0, 50)[0] == 0.0 and clopper_pearson(50, 50)[1] == 1.0


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"plant": {"mw": {"dist": "uniform", "low": 1.2, "high": 1.0}}}, "low <= high"),
        ({"plant": {"mq": 1.0}}, "unknown key plant.mq"),
        ({"optics": {}}, "unknown table"),
        ({"sensors": {"tilt_noise_rad": {"dist": "uniform", "low": -1.0, "high": 1.0}}}, ">= 0"),
        ({"timing": {"delay_periods": {"dist": "uniform", "low": 0, "high": 2}}}, "whole periods"),
        ({"timing": {"delay_periods": 50}}, "at most"),
        ({"plant": {"l": {"dist": "normal", "mean": 1.0, "std": 0.1}}}, "> 0"),
        ({"plant": {"mb": {"dist": "choice", "values": [1.0, 2.0], "weights": [1.0]}}}, "as many weights"),
        ({"plant": {"mb": {"dist": "gamma"}}}, "dist must be one of"),
    ],
)
def test_bad_uncertainty_is_refused_naming_the_key(data: dict, message: str) -> None:
    with pytest.raises(UsageError, match=message):
        parse_uncertainty(data, "u.toml")


def test_a_plant_that_eq_3_39_cannot_simulate_is_refused_before_running() -> None:
    unc = parse_uncertainty({"plant": {"l": {"dist": "uniform", "low": 0.01, "high": 1.0}}}, "u.toml")
    with pytest.raises(UsageError, match="sampled plant is invalid"):
        validate(McSpec("case3-matched", load_design(), unc))


def test_samples_follow_the_seed_and_the_run_index_only() -> None:
    unc = load_uncertainty()
    a = unc.sample(7, 3, 0.05)
    assert a == unc.sample(7, 3, 0.05)
    assert a != unc.sample(7, 4, 0.05) and a != unc.sample(8, 3, 0.05)
    assert 0.9 <= a["mw_factor"] <= 1.1 and a["delay_periods"] in (0.0, 1.0, 2.0)


def test_summary_orders_falls_first_and_counts_successes() -> None:
    table = {
        "run": np.arange(4),
        "balanced": np.array([True, False, True, False]),
        "settled": np.array([True, False, False, False]),
        "success": np.array([True, False, False, False]),
        "t_fail_s": np.array([np.nan, 2.0, np.nan, 1.0]),
        "iae_sum": np.array([1.0, 5.0, 3.0, 4.0]),
    }
    for c in ("peak_torque_nm", "saturation_count", "settle_tilt_s", "settle_position_s", "settle_yaw_s"):
        table[c] = np.zeros(4)
    for n in ("tilt", "tilt_rate", "position", "velocity", "yaw", "yaw_rate"):
        table[f"iae_{n}"] = np.zeros(4)
    s = summarise(table)
    assert s["successes"] == 1 and s["balanced"] == 2
    assert s["worst"] == [3, 1, 2, 0]


def test_the_sample_file_replays_the_monte_carlo_run_in_the_hil_loop(tmp_path: Path) -> None:
    """A worst-case sample written for `twmr hil --sample` gives the HIL's scalar loop (plant, disturbance,
    IMU biases; the twin standing in for the firmware, which the vcan suite proves equal) the same run."""
    data = {
        "plant": {k: {"dist": "uniform", "low": 0.8, "high": 1.2} for k in ("mw", "mb", "r", "l", "d")},
        "disturbance": {
            "matched_amplitude_nm": {"dist": "uniform", "low": 0.0, "high": 0.3},
            "matched_phase_rad": {"dist": "uniform", "low": -3.0, "high": 3.0},
        },
        "sensors": {
            k: {"dist": "normal", "mean": 0.0, "std": 0.003}
            for k in ("tilt_bias_rad", "tilt_rate_bias_radps", "yaw_rate_bias_radps")
        },
    }
    spec = McSpec("case3-matched", load_design(), parse_uncertainty(data, "u.toml"), seed=5, duration_s=3.0)
    table = simulate_runs(spec, [12])
    row = row_of(table, 12)
    path = tmp_path / "run-12.toml"
    path.write_text(sample_toml(spec, row))
    df = spec.run_design()
    pl, scen, bias = load_sample(path, make_plant(df.plant), spec.scen())
    assert pl.params.mb_kg == pytest.approx(make_plant(df.plant).params.mb_kg * row["mb_factor"], rel=1e-15)

    # What run_hil does with a sample: SampledLoop on the sample's plant and scenario, biased sensors.
    loop = SampledLoop(pl, scen, df.ts_s)
    loop.sensors = BiasedSensors(loop.sensors, bias)  # type: ignore[assignment]
    twin = TwinController(fixed_point_design(df))
    n = spec.steps()
    xs, us = np.empty((n, 6)), np.empty((n, 2))
    for k in range(n):
        u = twin(loop.sample())
        xs[k], us[k] = loop.x, u
        if k + 1 < n:
            loop.apply(*u)
    got = np.abs(xs - np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])).sum(axis=0) * df.ts_s
    want = [row[f"iae_{n}"] for n in ("tilt", "tilt_rate", "position", "velocity", "yaw", "yaw_rate")]
    assert got.tolist() == pytest.approx(want, rel=1e-9)
    assert float(np.abs(us).max()) == pytest.approx(row["peak_torque_nm"], rel=1e-12)
    assert not math.isnan(row["iae_sum"])


def test_run_index_prints_one_run_and_writes_its_sample(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["montecarlo", "case3-matched", "--duration", "0.5", "--run-index", "3", "--out", str(tmp_path),
               "--json"])  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["run"]["run"] == 3
    assert doc["rerun"].endswith("--run-index 3") and "--duration 0.5" in doc["rerun"]
    assert doc["hil"].startswith("twmr hil case3-matched --sample ")
    assert Path(doc["sample_file"]).exists()
    assert doc["hil"].endswith(f"--record {tmp_path / 'run-3.mcap'}") and doc["recording"] is None
    again = simulate_runs(McSpec("case3-matched", load_design(), load_uncertainty(), duration_s=0.5), [3])
    assert doc["run"]["iae_sum"] == float(again["iae_sum"][0])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["nope"], "unknown scenario"),
        (["case3-matched", "-n", "0"], "-n must be >= 1"),
        (["case3-matched", "--scheduler", "localhost"], "tcp://HOST:PORT"),
        (["case3-matched", "--controller", "pid"], "--controller"),
        (["case3-matched", "--batch", "x"], "--batch"),
        (["case3-matched", "--duration", "-1"], "--duration"),
        (["case3-matched", "--uncertainty", "/nonexistent.toml"], "cannot read uncertainty"),
    ],
)
def test_bad_input_is_one_line_before_any_cluster(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["montecarlo", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_worst_runs_carry_the_recording_command_and_link_the_recording_once_made(tmp_path: Path) -> None:
    """summary.json: each worst run's HIL command records to worst/run-K.mcap; the link appears when the file
    exists (after that HIL replay), and the summary rewritten then (e.g. by --resume) names it."""
    from twmr.report.mcjob import JobResult, write_outputs

    spec = McSpec("case3-matched", load_design(), load_uncertainty(), duration_s=0.3)
    table = simulate_runs(spec, list(range(6)))
    res = JobResult(table, summarise(table), {"runs": 6})
    argv = {"scenario": "case3-matched", "seed": 0, "controller": "twin", "duration": 0.3}
    doc = write_outputs(res, spec, tmp_path, argv, plots=False)
    worst = doc["summary"]["worst"]
    assert worst and doc["recordings"] == []
    for w in worst:
        mcap = tmp_path / "worst" / f"run-{w['run']}.mcap"
        assert w["hil"].endswith(f"--record {mcap}") and w["recording"] is None
    from test_recording import META, synthetic_run
    from twmr.hil.recording import Recorder

    first = tmp_path / "worst" / f"run-{worst[0]['run']}.mcap"
    rec = Recorder(first, META)
    synthetic_run(rec, steps=20)  # what `twmr hil --sample ... --record` leaves (the loop's hooks, 20 steps)
    rec.close()
    # A HIL replay that could not open its bus leaves an MCAP file with metadata and no step: not linked.
    second = tmp_path / "worst" / f"run-{worst[1]['run']}.mcap"
    Recorder(second, META).close()
    assert second.is_file()
    (tmp_path / "worst" / f"run-{worst[2]['run']}.mcap").write_bytes(b"not MCAP")
    doc = write_outputs(res, spec, tmp_path, argv, plots=False)
    assert doc["summary"]["worst"][0]["recording"] == str(first)
    assert [w["recording"] for w in doc["summary"]["worst"][1:]] == [None] * (len(worst) - 1)
    assert doc["recordings"] == [{"run": worst[0]["run"], "recording": str(first)}]
    assert json.loads((tmp_path / "summary.json").read_text())["recordings"] == doc["recordings"]
