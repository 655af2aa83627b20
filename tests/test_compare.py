"""``twmr compare``: the report builds for a small sweep, its JSON agrees with direct runs, bad input is one line."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from twmr.cli import main
from twmr.control.design import EtaBelowBoundWarning, design
from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import discrete_from_file, fixed_point_design
from twmr.mirror.twin import TwinController
from twmr.report import compare as cmp
from twmr.report import variants as var
from twmr.report.sweep import Cache, Job, Outcome, run_jobs
from twmr.sim.continuous import SimResult, simulate
from twmr.sim.metrics import evaluate
from twmr.sim.plant import plant
from twmr.sim.sampled import FloatRawController, simulate_sampled
from twmr.sim.scenarios import SCENARIOS

#: A small sweep on top of --quick: one Ts besides the design's, two word lengths, a 2 x 2 map.
SMALL = [
    "--quick",
    "--ts-grid",
    "0.5,5",
    "--word-grid",
    "12,16",
    "--s-frac-grid",
    "8",
    "--map-eta",
    "0.2,3.2",
    "--map-amplitude",
    "0.3",
    "--jobs",
    "2",
    "--vm",
    "never",  # the firmware-over-CAN variant stays skipped here (tests/test_hil_vcan.py covers it in the guest)
]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Build the small report once: the output folder, its JSON and the cache folder."""
    root = tmp_path_factory.mktemp("compare")
    out, cache = root / "report", root / "cache"
    rc = main(["compare", *SMALL, "--out", str(out), "--cache", str(cache)])
    assert rc == 0
    return {"out": out, "cache": cache, "doc": json.loads((out / "compare.json").read_text())}


def _direct_metrics(r: SimResult) -> dict[str, Any]:
    return evaluate(r).to_dict()


def _as_sim(res: Any, name: str) -> SimResult:
    return SimResult(res.scenario, res.plant, name, res.t, res.x, res.u, np.zeros((len(res.t), 2)), res.x_ref)


def _assert_states_equal(ours: dict[str, Any], direct: dict[str, Any]) -> None:
    for st in ("tilt", "position", "yaw", "velocity"):
        a, b = ours["states"][st], direct["states"][st]
        assert a["iae"] == pytest.approx(b["iae"], rel=1e-12, abs=1e-15), st
        assert a["ise"] == pytest.approx(b["ise"], rel=1e-12, abs=1e-15), st
        if b["stepinfo"] is None:
            assert a["stepinfo"] is None
            continue
        for fld in ("rise_time_s", "settling_time_s", "overshoot_pct", "peak", "peak_time_s", "undershoot_pct"):
            va, vb = a["stepinfo"][fld], b["stepinfo"][fld]
            assert (va is None) == (vb is None), (st, fld)
            if vb is not None:
                assert va == pytest.approx(vb, rel=1e-12, abs=1e-15), (st, fld)
    assert ours["control_energy"] == pytest.approx(direct["control_energy"], rel=1e-12)
    assert ours["chattering"] == pytest.approx(direct["chattering"], rel=1e-12)


@pytest.mark.slow
def test_report_builds_with_every_section_and_figure(built: dict[str, Any]) -> None:
    out = built["out"]
    md = (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    for heading in ("Headline", "Table 5.2", "Table 5.3", "Table 5.4", "Sample time sweep", "Robustness map", "HIL"):
        assert heading in md, heading
    assert page.startswith("<!DOCTYPE html>") and page.count("<table") >= 10
    figures = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert {"map.png", "word.png", "ts-summary.png", "overlay-case3-matched.png", "effort-case3-matched.png"} <= set(
        figures
    )
    for name in figures:
        assert (out / "figures" / name).stat().st_size > 10_000
        assert f"figures/{name}" in page and f"figures/{name}" in md


@pytest.mark.slow
def test_json_continuous_and_baseline_agree_with_simulate(built: dict[str, Any]) -> None:
    doc = built["doc"]
    df = load_design()
    scen = SCENARIOS["case3-matched"]
    pl = plant(df.plant)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EtaBelowBoundWarning)
        for variant, sliding in (("continuous", True), ("baseline", False)):
            d = design(pl, eta=df.eta, k_s=df.k, delta=df.delta, sliding=sliding, torque_limit_nm=df.torque_limit_nm)
            direct = _direct_metrics(simulate(d, scen, dt_out_s=0.001))
            ours = doc["scenarios"]["case3-matched"]["variants"][variant]["metrics"]
            _assert_states_equal(ours, direct)
            assert ours["sliding_peak_abs"] == pytest.approx(direct["sliding_peak_abs"], rel=1e-12)


@pytest.mark.slow
def test_json_discrete_and_twin_agree_with_simulate_sampled(built: dict[str, Any]) -> None:
    doc = built["doc"]
    df = load_design()
    scen = SCENARIOS["case3-matched"]
    pl = plant(df.plant)
    variants = doc["scenarios"]["case3-matched"]["variants"]
    r_float = simulate_sampled(pl, scen, FloatRawController(discrete_from_file(df)), df.ts_s)
    _assert_states_equal(variants["discrete"]["metrics"], _direct_metrics(_as_sim(r_float, "d")))
    r_twin = simulate_sampled(pl, scen, TwinController(fixed_point_design(df)), df.ts_s)
    _assert_states_equal(variants["twin"]["metrics"], _direct_metrics(_as_sim(r_twin, "t")))
    # A sweep point off the design's Ts, and one below the 1 ms floor (the adapter).
    for ts_ms in ("5", "0.5"):
        d = var.discrete_design_for(df.with_(ts_s=float(ts_ms) * 1e-3))
        r = simulate_sampled(pl, scen, FloatRawController(d), d.ts_s)
        _assert_states_equal(
            doc["sweeps"]["ts"]["case3-matched"]["discrete"][ts_ms]["metrics"], _direct_metrics(_as_sim(r, "d"))
        )
    r16 = simulate_sampled(pl, scen, TwinController(fixed_point_design(df.with_(word_bits=16))), df.ts_s)
    _assert_states_equal(
        doc["sweeps"]["word"]["case3-matched"]["twin"]["16"]["metrics"], _direct_metrics(_as_sim(r16, "t"))
    )


@pytest.mark.slow
@pytest.mark.requires_cc
def test_json_marks_refusals_skips_and_counts_c_mismatches(built: dict[str, Any]) -> None:
    doc = built["doc"]
    w12 = doc["sweeps"]["word"]["case3-matched"]["twin"]["12"]
    assert w12["status"] == "refused" and w12["reason"]
    assert "0.5" not in doc["sweeps"]["ts"]["case3-matched"]["twin"]  # the twin starts at 1 ms
    hil = doc["scenarios"]["case3-matched"]["variants"]["hil"]
    assert hil["status"] == "skipped" and hil["reason"]  # SMALL says --vm never: the HIL variant cannot run
    c = doc["scenarios"]["case3-matched"]["variants"]["twin"]["extra"]["c_core"]
    assert c["mismatches"] == 0 and c["steps"] == 3001, c  # the C core replays the twin's run (requires_cc)
    rounding = doc["scenarios"]["case3-matched"]["variants"]["twin"]["extra"]["rounding"]
    assert 0 < rounding["max_abs_torque_err_nm"] < 0.01
    assert set(doc["analysis"]["sentences"]) == {"ts", "q", "firmware"}


@pytest.mark.slow
def test_robustness_map_has_every_cell(built: dict[str, Any]) -> None:
    rob = built["doc"]["robustness"]
    for kind in ("continuous", "discrete"):
        m = rob[kind]
        assert m["amplitude_nm"] == [0.0, 0.3] and m["eta"] == [0.2, 3.2]
        assert len(m["rejection_ratio"]) == 2 and all(len(row) == 2 for row in m["rejection_ratio"])
        assert all(row[0] is None for row in m["rejection_ratio"])  # a = 0 is the reference
        ratios = [row[1] for row in m["rejection_ratio"]]
        assert all(r is not None and 0 <= r < 1 for r in ratios)
        assert ratios[1] < ratios[0]  # a larger eta rejects more


@pytest.mark.slow
def test_rerun_reads_everything_from_the_cache(built: dict[str, Any]) -> None:
    cfg = cmp.make_config(
        quick=True, ts_grid_ms=(0.5, 5), word_grid=(12, 16), s_frac_grid=(8,), map_eta=(0.2, 3.2), map_amplitude=(0.3,)
    )
    res = cmp.run_compare(cfg, workers=1, cache_dir=built["cache"], progress=False)
    assert res.stats.computed == 0 and res.stats.cached == res.stats.total
    first = built["doc"]["scenarios"]["case3-matched"]["variants"]["twin"]["metrics"]
    assert res.doc["scenarios"]["case3-matched"]["variants"]["twin"]["metrics"]["states"] == first["states"]


# ------------------------------------------------------------------------------------ pieces ----
@pytest.mark.parametrize("ts_s", [0.001, 0.005])
def test_sub_millisecond_adapter_matches_discretise(ts_s: float) -> None:
    df = load_design().with_(ts_s=ts_s)
    ref = discrete_from_file(df)
    ours = var._discretise_below_floor(df)
    np.testing.assert_allclose(ours.k, ref.k, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ours.phi, ref.phi, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ours.gam, ref.gam, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ours.m, ref.m, rtol=1e-10)


def _job(kind: str, **design_changes: Any) -> Job:
    df = load_design().with_(**design_changes)
    return Job(kind, {"design": var.design_dict(df), "scenario": var.scenario_spec("case1-tilt-large")})


def test_a_variant_that_falls_over_is_a_result() -> None:
    out = var.run_job(_job("discrete", torque_limit_nm=5.0))
    assert out.data["status"] == "unstable" and "fell" in out.data["reason"]
    assert out.data["metrics"] is None


def test_an_unimplementable_word_length_is_refused_not_raised() -> None:
    out = var.run_job(_job("twin", word_bits=10))
    assert out.data["status"] == "refused" and "LSB" in out.data["reason"]


def test_matched_amplitude_scales_the_thesis_disturbance() -> None:
    scen = var.build_scenario(var.scenario_spec("case3-matched", matched_amplitude=0.2))
    xi = scen.disturbances.matched(math.pi / 2)
    assert xi == pytest.approx([0.2, 0.0], abs=1e-12)
    plain = var.build_scenario(var.scenario_spec("case1-mixed", matched_amplitude=0.1))
    assert plain.disturbances.matched(0.0) == pytest.approx([0.0, -0.1], abs=1e-12)


def _square(job: Job) -> Outcome:
    return Outcome({"value": job.params["v"] ** 2}, {"a": np.arange(job.params["v"])})


def test_sweep_cache_resumes_and_keys_follow_params_and_code(tmp_path: Path) -> None:
    cache = Cache(tmp_path / "c")
    jobs = [Job("sq", {"v": v}) for v in (1, 2, 3, 2)]
    outs, stats = run_jobs(_square, jobs, workers=2, cache=cache, fingerprint="A", progress=False)
    assert [o.data["value"] for o in outs] == [1, 4, 9, 4] and stats.computed == 3
    outs2, stats2 = run_jobs(_square, jobs, workers=2, cache=cache, fingerprint="A", progress=False)
    assert stats2.computed == 0 and all(o.cached for o in outs2)
    assert np.array_equal(outs2[2].arrays["a"], np.arange(3))
    # A damaged entry is recomputed; a new code fingerprint recomputes everything.
    damaged = next(iter((tmp_path / "c").rglob("*.json")))
    damaged.write_text("{not json")
    _, stats3 = run_jobs(_square, jobs, workers=1, cache=cache, fingerprint="A", progress=False)
    assert stats3.computed == 1
    _, stats4 = run_jobs(_square, jobs, workers=1, cache=cache, fingerprint="B", progress=False)
    assert stats4.computed == 3


# ------------------------------------------------------------------------------- bad input ----
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenarios", "case9-nothing"], "unknown scenario 'case9-nothing'"),
        (["--ts-grid", ""], "empty sweep"),
        (["--map-eta", ","], "empty sweep"),
        (["--ts-grid", "0.1,5"], "outside the supported 0.5-20 ms"),
        (["--ts-grid", "25"], "outside the supported"),
        (["--ts", "0.5"], "outside the 1-20 ms"),
        (["--word-grid", "40"], "outside the twin's 8-32 bits"),
        (["--word-grid", "16.5"], "whole numbers of bits"),
        (["--map-eta", "0,1"], "eta must be positive"),
        (["--plant", "moon"], "unknown plant preset"),
        (["--jobs", "0"], "--jobs"),
    ],
)
def test_bad_input_is_one_line(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["compare", "--quick", "--out", str(tmp_path / "o"), "--no-cache", *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


def test_output_folder_that_is_a_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "report"
    f.write_text("not a folder")
    for target in (f, f / "sub"):
        rc = main(["compare", "--quick", "--no-cache", "--out", str(target)])
        err = capsys.readouterr().err
        assert rc == 2 and "is a file" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------- recordings of the HIL runs ----
def test_every_hil_run_is_recorded_and_the_notable_ones_are_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """run_hil_variant records each firmware-over-CAN run (a failed one too) and links the file; a run that
    left no file links none. The rig is faked here (no vcan on this kernel): a run_hil that writes a real
    MCAP recording through the recorder, as the loop does, then returns or raises."""
    from types import SimpleNamespace

    from test_recording import META, synthetic_run
    from twmr.hil import loop as hil_loop
    from twmr.hil.recording import Recorder, info
    from twmr.sim.scenarios import scenario

    cfg = cmp.make_config(quick=True)
    scen = scenario("case3-matched")
    calls: list[Path | None] = []

    def fake_run_hil(name: str, *, record_path: Path | None = None, **_: Any) -> Any:
        calls.append(record_path)
        if record_path is not None and mode != "no-file":
            rec = Recorder(record_path, META)
            synthetic_run(rec, steps=20)
            rec.close()
        elif record_path is not None:  # what a run that could not open its bus leaves: metadata, no step
            Recorder(record_path, META).close()
        if mode == "fails":
            raise RuntimeError("firmware exited with code 139")
        t = np.arange(0, 1.0, 0.005)
        x_ref = np.array([scen.setpoints.x_ref(float(tt)) for tt in t])
        sim = SimResult(name, "table-5.1", "hil", t, np.zeros((len(t), 6)), np.zeros((len(t), 2)),
                        np.zeros((len(t), 2)), x_ref)  # fmt: skip
        first = [SimpleNamespace(step=7)] if mode == "mismatch" else []
        return SimpleNamespace(sim=sim, mismatches=len(first), steps=len(t), mismatch_examples=first)

    monkeypatch.setattr(hil_loop, "run_hil", fake_run_hil)
    entries = {}
    for mode in ("fails", "mismatch", "no-file"):
        rp = tmp_path / cmp.recording_link(mode)
        if mode == "mismatch":  # a stale file of an earlier run must be replaced, not linked as it was
            rp.parent.mkdir(parents=True, exist_ok=True)
            rp.write_bytes(b"stale")
        entries[mode], _ = cmp.run_hil_variant(cfg, scen, rp)
        assert calls[-1] == rp
    assert entries["fails"]["status"] == "failed" and "code 139" in entries["fails"]["reason"]
    assert entries["fails"]["recording"] == str(tmp_path / "recordings" / "hil-fails.mcap")
    assert info(Path(entries["mismatch"]["recording"])).counts  # the new recording, readable
    assert cmp.recording_link("no-file") and (tmp_path / cmp.recording_link("no-file")).is_file()
    assert "recording" not in entries["no-file"]  # an empty recording is not linked
    assert entries["mismatch"]["extra"]["first_mismatch_step"] == 7

    # The document's list: every recorded run, notable first, each with its replay command.
    ok = {**entries["mismatch"], "status": "ok", "extra": {"first_mismatch_step": None, "mismatches": 0}}
    doc_scen = {n: {"variants": {"hil": e}} for n, e in
                (("clean", ok), ("fails", entries["fails"]), ("mismatch", {**entries["mismatch"], "status": "ok"}),
                 ("no-file", entries["no-file"]))}  # fmt: skip
    rows = cmp.hil_recordings(doc_scen)
    assert [(r["scenario"], r["notable"]) for r in rows] == [
        ("fails", "failed"), ("mismatch", "first mismatch at step 7"), ("clean", None)]  # fmt: skip
    assert rows[0]["replay"] == f"twmr replay {entries['fails']['recording']}"
    assert cmp.notable_reason({"status": "skipped", "reason": "no vcan"}) is None
    assert cmp.notable_reason({"status": "unstable"}) == "unstable"


def test_the_report_links_the_recordings_and_names_the_notable_runs(built: dict[str, Any]) -> None:
    from twmr.report import document

    doc = json.loads(json.dumps(built["doc"]))
    assert doc["recordings"] == []  # on this kernel the HIL variant is skipped: nothing recorded, nothing linked
    rec = cmp.recording_link("case3-matched")
    assert rec == "recordings/hil-case3-matched.mcap"  # relative to the report folder: survives the guest's copy
    doc["hil"] = {"available": True, "reason": None}
    doc["scenarios"]["case3-matched"]["variants"]["hil"] = {
        "status": "unstable",
        "reason": "fell at 1.2 s",
        "extra": {"mismatches": 3, "steps": 240},
        "recording": rec,
    }
    doc["recordings"] = cmp.hil_recordings(doc["scenarios"])
    d = document.Document("t")
    document._hil_section(d, doc, {})
    md, page = d.to_markdown(), d.to_html()
    assert "[hil-case3-matched.mcap](recordings/hil-case3-matched.mcap)" in md
    assert "**Notable runs**" in md and "case3-matched: unstable" in md and f"`twmr replay {rec}` in this folder" in md
    assert '<a href="recordings/hil-case3-matched.mcap">hil-case3-matched.mcap</a>' in page


def test_twmr_compare_links_the_recording_of_a_failed_hil_run(
    built: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The command end to end (the sweep from the cache; the rig faked: a run_hil that records, then the
    firmware dies): compare.json names the recording relative to the report folder, the file is there, and
    the summary says which run is notable."""
    from test_recording import META, synthetic_run
    from twmr.hil import loop as hil_loop
    from twmr.hil.recording import Recorder, info

    def dying_run_hil(name: str, *, record_path: Path | None = None, **_: Any) -> Any:
        assert record_path is not None
        rec = Recorder(record_path, META)
        synthetic_run(rec, steps=20)
        rec.close()
        raise RuntimeError("firmware exited with code 139")

    monkeypatch.setattr(cmp, "hil_availability", lambda channel="vcan0": (True, ""))
    monkeypatch.setattr(hil_loop, "run_hil", dying_run_hil)
    out = tmp_path / "report"
    (out / "recordings").mkdir(parents=True)
    (out / "recordings" / "hil-case2-matched.mcap").write_bytes(b"an earlier report's")
    assert main(["compare", *SMALL, "--out", str(out), "--cache", str(built["cache"])]) == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "compare.json").read_text())
    rel = "recordings/hil-case3-matched.mcap"
    assert doc["scenarios"]["case3-matched"]["variants"]["hil"]["recording"] == rel
    assert [(r["scenario"], r["notable"], r["recording"]) for r in doc["recordings"]] == [
        ("case3-matched", "failed", rel)]  # fmt: skip
    assert info(out / rel).counts
    assert not (out / "recordings" / "hil-case2-matched.mcap").exists()  # stale recordings go with the report
    assert f"notable: case3-matched over CAN: failed; recording {out / rel}" in printed
    assert f"({rel})" in (out / "report.md").read_text()
