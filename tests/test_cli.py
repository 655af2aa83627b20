"""The `twmr design` and `twmr simulate` commands: outputs, files, every bad-input path (one line, exit code)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from twmr import cli
from twmr.commands import _common
from twmr.sim.plant import Plant, plant

SHORT = ["--duration", "2"]  # keep CLI runs fast where the full scenario is not the point


def _one_error_line(err: str, *, contains: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("twmr: error: "), err
    assert contains in lines[0], err
    assert "Traceback" not in err


def test_design_prints_preset_matrices_gain_eigenvalues_and_eta_bound(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--plant", "thesis-eq-5.1"]) == 0
    out, err = capsys.readouterr()
    assert "plant preset: thesis-eq-5.1" in out
    for name in ("A =", "B =", "K =", "G =", "closed-loop eigenvalues", "eq. 4.45 bound"):
        assert name in out
    assert "-12.8028" in out and "1.2148" in out
    assert err == ""


def test_design_json_reproduces_eq_5_4_and_has_stable_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report) == {"plant", "controller", "closed_loop_eigenvalues", "eta_bound"}
    assert report["plant"]["preset"] == "thesis-eq-5.1"
    k = np.array(report["controller"]["K"])
    np.testing.assert_array_equal(np.round(k[0], 3), [-12.803, -1.308, 2.236, 1.215, 1.118, 0.558])
    assert all(e["re"] < 0 for e in report["closed_loop_eigenvalues"])
    assert report["eta_bound"]["eta_satisfies_bound"] is True


def test_design_eta_auto_uses_the_eq_4_45_bound(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--eta", "auto", "--matched-bound", "0.05", "--unmatched-bound", "0", "--json"]) == 0
    c = json.loads(capsys.readouterr().out)["controller"]
    assert c["eta"] == pytest.approx(0.15) == pytest.approx(c["eta_bound_eq_4_45"])


def test_design_pole_placement_reports_the_case_4_poles(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--nominal", "place", "--json"]) == 0
    eig = json.loads(capsys.readouterr().out)["closed_loop_eigenvalues"]
    got = [complex(e["re"], e["im"]) for e in eig]  # printed sorted by real, then imaginary part
    expected = sorted([-6, -4.5, -1.5 + 0.25j, -1.5 - 0.25j, -3 + 0.5j, -3 - 0.5j], key=lambda v: (v.real, v.imag))
    np.testing.assert_allclose(got, expected, atol=1e-8)


def test_eta_below_the_bound_prints_one_warning_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--eta", "0.1"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("twmr: warning: eta = 0.1 is below the eq. 4.45 bound")


def test_simulate_prints_the_three_thesis_tables(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["simulate", "case3-matched", "--plant", "thesis-eq-5.1", "--controller", "oismc", "lqr"]) == 0
    out = capsys.readouterr().out
    for table in ("Table 5.2", "Table 5.3", "Table 5.4"):
        assert table in out
    header = "Methods  Rise time  Settling time  Overshoot  Transient time  Peak time       Peak  Undershoot        IAE"
    assert out.count(header) == 3
    assert out.count("\nOISMC ") >= 4 and out.count("\nLQR ") >= 4
    assert "plant preset: thesis-eq-5.1" in out
    assert "note: LQR yaw: not settled" in out


def test_simulate_json_is_one_object_with_metrics_per_controller_per_state(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["simulate", "case3-matched", "--json"]) == 0
    out = capsys.readouterr().out
    report = json.loads(out)  # the whole output is one JSON object
    assert set(report) == {"twmr_version", "scenario", "plant", "controllers", "metrics", "step_conversion", "files"}
    assert report["plant"]["preset"] == "thesis-eq-5.1"
    assert report["scenario"]["name"] == "case3-matched"
    assert list(report["controllers"]) == ["oismc", "lqr"]
    assert report["controllers"]["oismc"]["eta"] == 0.2
    for c in ("oismc", "lqr"):
        states = report["metrics"][c]["states"]
        assert list(states) == ["tilt", "tilt_rate", "position", "velocity", "yaw", "yaw_rate"]
        assert states["tilt"]["stepinfo"]["yfinal"] == pytest.approx(0.3)
        assert states["tilt_rate"]["stepinfo"] is None
        assert "starts at its reference" in states["tilt_rate"]["stepinfo_reason"]
    m = report["metrics"]
    assert m["oismc"]["states"]["yaw"]["iae"] < 0.5 * m["lqr"]["states"]["yaw"]["iae"]
    assert report["files"] == {"plot": None, "csv": []}


def test_simulate_writes_the_overlay_plot_and_one_csv_per_controller(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png, csv = tmp_path / "run.png", tmp_path / "run.csv"
    assert cli.main(["simulate", "case3-matched", *SHORT, "--plot", str(png), "--csv", str(csv), "--json"]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert files["plot"] == str(png)
    assert files["csv"] == [str(tmp_path / "run-oismc.csv"), str(tmp_path / "run-lqr.csv")]
    for name in files["csv"]:
        text = Path(name).read_text().splitlines()
        assert text[0].startswith("# scenario,case3-matched,plant,thesis-eq-5.1,controller,")
        assert len(text) == 2 + 201


def test_simulate_with_one_controller_writes_the_csv_file_itself(tmp_path: Path) -> None:
    csv = tmp_path / "one.csv"
    assert cli.main(["simulate", "case1-rates", *SHORT, "--controller", "lqr", "--csv", str(csv)]) == 0
    assert csv.exists() and not (tmp_path / "one-lqr.csv").exists()


def test_simulate_overrides_initial_state_and_duration(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["simulate", "case1-rates", "--x0", "0.1,0,0.2,0,0,0", "--duration", "3", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scenario"]["x0"] == [0.1, 0.0, 0.2, 0.0, 0.0, 0.0]
    assert report["metrics"]["oismc"]["duration_s"] == pytest.approx(3.0)


def test_param_override_changes_the_nonlinear_plant(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["design", "--plant", "table-5.1", "--json", "--eta", "auto"]
    small = ["--param", "mw_kg=0.5", "--param", "mb_kg=7", "--param", "r_m=0.07", "--param", "d_m=0.41"]
    assert cli.main([*args, *small]) == 0
    a = np.array(json.loads(capsys.readouterr().out)["plant"]["A"])
    assert a[1, 0] == pytest.approx(73.690, abs=5e-4)  # the hidden eq. 5.1 robot


def test_param_on_the_printed_plant_warns_that_a_and_b_stay(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--param", "mb_kg=70"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "keeps the printed A and B" in err[0]


@pytest.mark.parametrize(
    ("argv", "contains"),
    [
        (["simulate", "case9-nothing"], "unknown scenario 'case9-nothing'"),
        (["simulate", "case3-matched", "--plant", "segway"], "unknown plant preset 'segway'"),
        (["design", "--plant", "segway"], "unknown plant preset 'segway'"),
        (["design", "--param", "mb_kg=-1"], "mb_kg must be a positive"),
        (["design", "--param", "r_m=0"], "r_m must be a positive"),
        (["simulate", "case3-matched", "--param", "l_m=-0.3"], "l_m must be a positive"),
        (["design", "--param", "mass=1"], "unknown parameter 'mass'"),
        (["design", "--param", "mb_kg"], "expected NAME=VALUE"),
        (["design", "--param", "mb_kg=heavy"], "expected a number"),
        (["design", "--eta", "0"], "--eta must be positive"),
        (["design", "--eta", "-0.2"], "--eta must be positive"),
        (["design", "--eta", "nan"], "finite"),
        (["design", "--k", "0"], "--k must be positive"),
        (["design", "--delta", "-0.005"], "--delta must be positive"),
        (["simulate", "case3-matched", "--eta", "-1"], "--eta must be positive"),
        (["simulate", "case3-matched", "--torque-limit", "0"], "--torque-limit must be positive"),
        (["design", "--q", "1,2,3"], "expected 6 comma-separated numbers"),
        (["design", "--r", "0,1"], "R must have 2 positive"),
        (["design", "--rho", "-0.1"], "--rho must be non-negative"),
        (["simulate", "case3-matched", "--x0", "1,2,3"], "expected 6 comma-separated numbers"),
        (["simulate", "case3-matched", "--x0", "2,0,0,0,0,0"], "beyond pi/2"),
        (["simulate", "case3-matched", "--duration", "0"], "--duration must be positive"),
        (["simulate", "case3-matched", "--dt", "-1"], "--dt must be positive"),
        (["simulate", "case3-matched", "--controller", "pid"], "unknown controller 'pid'"),
        (["simulate", "case3-matched", "--plot", "/nonexistent/dir/x.png"], "does not exist"),
        (["simulate", "case3-matched", "--csv", "/nonexistent/dir/x.csv"], "does not exist"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv: list[str], contains: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert out == ""
    _one_error_line(err, contains=contains)


def test_unsupported_plot_format_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["simulate", "case1-rates", *SHORT, "--plot", str(tmp_path / "x.gif")]) == 2
    _one_error_line(capsys.readouterr().err, contains="use a file name ending in .png")


def test_argparse_errors_are_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["simulate", "case3-matched", "--smoothing", "bang"])
    assert exc.value.code == 2
    _one_error_line(capsys.readouterr().err, contains="invalid choice: 'bang'")
    with pytest.raises(SystemExit) as exc:
        cli.main(["simulate"])
    assert exc.value.code == 2
    _one_error_line(capsys.readouterr().err, contains="SCENARIO")


def test_uncontrollable_pair_is_one_line_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # No physical parameter set makes eq. 3.41 uncontrollable (b21 != 0 and a41 b21 != a21 b41 always),
    # so feed the command a plant whose torque difference cannot reach the yaw.
    def broken(name: str, params: object = None) -> Plant:
        good = plant(name)
        b = good.b.copy()
        b[5, :] = 0.0
        return Plant(good.name, good.description, good.nonlinear, good.params, good.a, b)

    monkeypatch.setattr(_common, "plant", broken)
    assert cli.main(["design"]) == 2
    _one_error_line(capsys.readouterr().err, contains="not controllable")


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "case1-tilt-large", "--torque-limit", "1"],
        ["simulate", "case1-tilt-large", "--x0", "1.2,0,0,0,0,0", "--torque-limit", "2"],
    ],
)
def test_a_falling_robot_is_one_line_exit_3(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(argv) == 3
    out, err = capsys.readouterr()
    assert out == ""
    _one_error_line(err, contains="the robot fell")


def test_a_stalled_solver_is_one_line_exit_3(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["simulate", "case3-matched", "--duration", "1", "--smoothing", "sign", "--integrator", "adaptive"]
    assert cli.main(argv) == 3
    _one_error_line(capsys.readouterr().err, contains="solver stalled")


def test_help_texts_teach_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    for command in ("design", "simulate"):
        with pytest.raises(SystemExit) as exc:
            cli.main([command, "--help"])
        assert exc.value.code == 0
        text = capsys.readouterr().out
        assert "--plant" in text and "--eta" in text and "--param" in text
    with pytest.raises(SystemExit):
        cli.main(["simulate", "--help"])
    text = capsys.readouterr().out
    assert "FILE-<controller>.csv" in text and "exit codes" in text


def test_design_on_the_eq_5_1_robot_uses_its_own_parameters(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--plant", "eq-5.1-robot"]) == 0
    params = capsys.readouterr().out.splitlines()[1]
    assert "mw_kg=0.5," in params and "mb_kg=7," in params, params


def test_param_overrides_one_value_of_the_preset_and_keeps_the_rest(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--plant", "eq-5.1-robot", "--param", "mw_kg=1"]) == 0
    params = capsys.readouterr().out.splitlines()[1]
    assert "mw_kg=1," in params and "mb_kg=7," in params, params


def test_unknown_option_hint_names_the_subcommand_help_and_the_prefix_is_single(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["design", "--no-such-option"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    _one_error_line(err, contains="see 'twmr design --help'")
    assert err.count("twmr:") == 1, err


def test_every_help_ends_with_the_one_exit_code_table(capsys: pytest.CaptureFixture[str]) -> None:
    from twmr.errors import exit_code_help

    parser = cli.build_parser()
    sub = cli._subparser(parser, "design")
    assert sub is not None
    for name in ("codegen", "compare", "design", "faults", "flash", "hil", "pil", "replay", "scenarios", "simulate"):
        sp = cli._subparser(parser, name)
        assert sp is not None
        assert sp.format_help().rstrip().endswith(exit_code_help()), name


def test_help_examples_name_only_existing_scenarios() -> None:
    import re

    from twmr.sim.scenarios import SCENARIOS

    parser = cli.build_parser()
    for name in ("compare", "design", "faults", "hil", "pil", "replay", "simulate", "verify"):
        sp = cli._subparser(parser, name)
        assert sp is not None
        text = f"{sp.description}\n{sp.epilog}"  # the raw examples (option help is wrapped at hyphens)
        for found in re.findall(r"\b(case\d-[a-z0-9-]+|setpoint-[a-z]+)\b", text):
            assert found in SCENARIOS, f"twmr {name} --help names unknown scenario {found!r}"


def test_design_file_shows_what_the_firmware_runs(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--design", "design/default.toml"]) == 0
    out = capsys.readouterr().out
    assert "K at Ts = 5 ms" in out
    assert "continuous bound (eq. 4.45): eta >= 0.3458" in out
    assert "sampled limit: eta < delta (2/Ts - k) = 1.985" in out
    assert "s               2^-28" in out  # the fixed-point format of s


def test_design_file_json_has_both_eta_bounds_and_the_formats(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--design", "design/default.toml", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["eta_bounds"]["sampled_limit"] == pytest.approx(0.005 * (2 / 0.005 - 3))
    assert rep["eta_bounds"]["continuous_eq_4_45"] == pytest.approx(0.3458, abs=1e-4)
    assert rep["fixed_point"]["signals"]["s"]["frac_bits"] == 28
    assert len(rep["K_discrete"]) == 2 and len(rep["K_discrete"][0]) == 6


def test_design_file_refuses_options_it_would_ignore(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["design", "--design", "design/default.toml", "--eta", "1"]) == 2
    _one_error_line(capsys.readouterr().err, contains="drop --eta")


def test_codegen_check_ignores_the_path_of_an_identical_design(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    copy = tmp_path / "same.toml"
    copy.write_text((Path(__file__).resolve().parents[1] / "design" / "default.toml").read_text())
    assert cli.main(["codegen", "--check", "--design", str(copy)]) == 0


def test_codegen_check_shows_the_diff_of_real_drift(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    changed = tmp_path / "changed.toml"
    changed.write_text("[sliding]\neta = 0.25\n")
    assert cli.main(["codegen", "--check", "--design", str(changed)]) == 1
    cap = capsys.readouterr()
    assert "-eta M[0][0]" in cap.out and cap.out.count("\n+") >= 1  # a unified diff of the gain tables
    _one_error_line(cap.err, contains="differ from what")


def test_bitrate_reaches_python_can(monkeypatch: pytest.MonkeyPatch) -> None:
    import can

    from twmr.commands import hil as hil_cmd

    seen: dict[str, object] = {}

    def fake_run_hil(*_: object, **kw: object) -> None:
        seen.update(can.util.load_config(config={"interface": kw["interface"], "channel": kw["channel"]}))
        raise KeyboardInterrupt  # stop here: the bus is what this test is about

    monkeypatch.setenv("CAN_BITRATE", "")  # restored (unset) after the test; empty = not set for python-can
    monkeypatch.setattr(hil_cmd, "run_hil", fake_run_hil)
    argv = ["hil", "case3-matched", "--interface", "virtual", "--channel", "x", "--bitrate", "250000", "--no-firmware"]
    assert cli.main(argv) == 130
    assert seen["bitrate"] == 250000


def test_plot_titles_name_the_scenarios_own_thesis_figures() -> None:
    from twmr.report.figures import THESIS_FIGURES, panel_title
    from twmr.sim.scenarios import SCENARIOS

    assert panel_title("case3-unmatched", "tilt", "tilt angle x1") == "tilt angle x1 (Figure 5.28)"
    assert panel_title("case1-position-yaw", "yaw", "yaw angle x5") == "yaw angle x5 (Figure 5.3)"
    assert panel_title("setpoint-step", "tilt", "tilt angle x1") == "tilt angle x1"  # not in the thesis
    import re

    for name, figs in THESIS_FIGURES.items():
        m = re.search(r"Figures? 5\.(\d+)(?:-5\.(\d+))?", SCENARIOS[name].source)
        assert m, name
        first, last = int(m.group(1)), int(m.group(2) or m.group(1))
        for fig in figs.values():  # every figure named is one the scenario's own source lists
            assert first <= int(fig.removeprefix("Figure 5.")) <= last, (name, fig)
