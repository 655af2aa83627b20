"""``twmr compare``: the discrete-vs-continuous report (continuous, float, fixed-point twin, firmware; sweeps)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from twmr.commands._common import add_scenario_option, parse_float, print_written
from twmr.errors import UsageError
from twmr.hil import guest as guest
from twmr.report.compare import (
    DEFAULT_MAP_AMPLITUDE,
    DEFAULT_MAP_ETA,
    DEFAULT_S_FRAC_GRID,
    DEFAULT_TS_GRID_MS,
    DEFAULT_WORD_GRID,
    RECORDINGS,
    VARIANTS,
    CompareConfig,
    cpu_count,
    default_cache_dir,
    make_config,
    run_compare,
)
from twmr.sim.continuous import warn_design_eta

_DESCRIPTION = """\
What does implementing the thesis controller on a microcontroller cost?
For each scenario on one plant preset, run the same design (design/default.toml
or --design) as:

"""

_EPILOG = """\
sweeps (each point is one cached run; a run that falls over is a result, 'unstable'):
  Ts         the float discrete OISMC, the twin and the discrete nominal law from 0.5 to 20 ms
             (the twin and the firmware support 1-20 ms, the float controller 0.5-20 ms)
  word       the twin with W-bit words (8-32; the generated C builds 16 and 32)
  s frac     the twin with the fraction bits of the sliding variable s pinned
  map        disturbance-rejection ratio over matched amplitude x eta, continuous and
             discrete: is eq. 4.45 (eta >= |GBD||xi| + rho) the real boundary?

output (in --out, default out/compare): report.md, report.html (open in a browser),
compare.json (every number), figures/*.png, and recordings/hil-SCENARIO.mcap: every
firmware-over-CAN run recorded for Foxglove / PlotJuggler, linked from the report; the
notable ones (failed, fell, not settled, a first mismatch) are named first. Results are cached in build/compare-cache
keyed by the design, the scenario and the code, so an interrupted run resumes.

examples:
  twmr compare --quick                                   # one scenario, small sweeps (~1 min)
  twmr compare                                           # everything (a few minutes on 2 cores)
  twmr compare --scenario case3-matched case4-place --plant thesis-eq-5.1
  twmr compare --quick --ts-grid-ms 1,2,5,10 --word-grid 14,16,32 --out out/small
  bash hil/vm/run-in-guest.sh --rwdir out -- .venv/bin/twmr compare --quick   # with the HIL over vcan

"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare",
        help="discrete vs continuous report: continuous, float, fixed-point twin, firmware; Ts/word/eta sweeps",
        description=_DESCRIPTION
        + "\n".join(f"  {k:<18} {v}" for k, v in VARIANTS.items())
        + "\n\nand tabulate rise, settling, overshoot, transient, peak time, peak, undershoot and IAE in the\n"
        "layout of thesis Tables 5.2-5.4 with the ratio to the continuous design, the thesis' own numbers\n"
        "beside ours, and the differences explained.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_option(p, "scenarios to compare (default: every thesis scenario; --quick: case3-matched)")
    p.add_argument(
        "--plant", default=None, metavar="PRESET", help="plant preset (default: the design file's, table-5.1)"
    )
    p.add_argument("--design", default=None, metavar="FILE.toml", help="design file (default: design/default.toml)")
    p.add_argument(
        "--ts-ms",
        "--ts",
        dest="ts",
        default=None,
        metavar="MS",
        help="sample time of the main comparison in ms, 1-20 (default: the design's)",
    )
    p.add_argument("--out", default="out/compare", metavar="DIR", help="report folder (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print compare.json to stdout instead of the summary")
    p.add_argument("--quick", action="store_true", help="one scenario and three points per sweep (CI, tests)")
    p.add_argument("--jobs", default=None, metavar="N", help="worker processes (default: every core)")
    p.add_argument("--no-cache", action="store_true", help="recompute everything and store nothing")
    p.add_argument("--cache", default=None, metavar="DIR", help=f"cache folder (default: {default_cache_dir()})")
    p.add_argument("--no-hil", action="store_true", help="do not try the firmware-over-CAN variant")
    p.add_argument("--vm", choices=("auto", "always", "never"), default="auto",
                   help="run the firmware-over-CAN variant inside the vcan guest kernel: auto = when this kernel "
                   "has no CAN (the other variants run here first; the guest reads them from the cache)")  # fmt: skip
    p.add_argument("--result-file", type=Path, help=argparse.SUPPRESS)  # used by the guest re-run
    g = p.add_argument_group("sweep grids (comma-separated)")
    g.add_argument(
        "--ts-grid-ms",
        "--ts-grid",
        dest="ts_grid",
        default=None,
        metavar="MS,...",
        help="sample times in ms, 0.5-20 (default " + ",".join(f"{v:g}" for v in DEFAULT_TS_GRID_MS) + ")",
    )
    g.add_argument(
        "--word-grid",
        default=None,
        metavar="BITS,...",
        help="word lengths, 8-32 (default " + ",".join(map(str, DEFAULT_WORD_GRID)) + ")",
    )
    g.add_argument(
        "--s-frac-grid",
        default=None,
        metavar="BITS,...",
        help="fraction bits of s (default " + ",".join(map(str, DEFAULT_S_FRAC_GRID)) + ")",
    )
    g.add_argument(
        "--map-eta",
        default=None,
        metavar="ETA,...",
        help="eta values of the map (default " + ",".join(f"{v:g}" for v in DEFAULT_MAP_ETA) + ")",
    )
    g.add_argument(
        "--map-amplitude",
        default=None,
        metavar="NM,...",
        help="matched amplitudes of the map, N*m (default "
        + ",".join(f"{v:g}" for v in DEFAULT_MAP_AMPLITUDE)
        + "; 0 is always added)",
    )
    p.set_defaults(func=run)


def _floats(option: str, text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    return tuple(parse_float(option, t) for t in text.replace(" ", "").split(",") if t != "")


def _ints(option: str, text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    out = []
    for t in text.replace(" ", "").split(","):
        if t == "":
            continue
        try:
            out.append(int(t))
        except ValueError:
            raise UsageError(f"{option}: expected whole numbers of bits, got {t!r}") from None
    return tuple(out)


def run(args: argparse.Namespace) -> int:
    out_dir = Path(args.out)
    from twmr.report.document import check_out_dir, finite, write_report  # matplotlib: only when a report is written

    check_out_dir(out_dir)
    jobs = cpu_count() if args.jobs is None else int(parse_float("--jobs", args.jobs, positive=True))
    if args.jobs is not None and (jobs < 1 or float(args.jobs) != jobs):
        raise UsageError(f"--jobs must be a whole number >= 1, got {args.jobs}")
    if jobs > 4 * cpu_count():
        raise UsageError(f"--jobs {jobs}: more than 4 workers per core ({cpu_count()} here) only adds memory")
    cfg = make_config(
        scenarios=args.scenarios,
        plant=args.plant,
        design_path=args.design,
        ts_ms=None if args.ts is None else parse_float("--ts", args.ts, positive=True),
        quick=args.quick,
        ts_grid_ms=_floats("--ts-grid", args.ts_grid),
        word_grid=_ints("--word-grid", args.word_grid),
        s_frac_grid=_ints("--s-frac-grid", args.s_frac_grid),
        map_eta=_floats("--map-eta", args.map_eta),
        map_amplitude=_floats("--map-amplitude", args.map_amplitude),
        hil=not args.no_hil,
    )
    warn_design_eta(cfg.design, None, cfg.scenarios)  # eq. 4.45 against each scenario's own disturbances
    cache_dir = None if args.no_cache else (Path(args.cache) if args.cache else default_cache_dir())
    argv = ["twmr", "compare", *sys.argv[2:]] if sys.argv[1:2] == ["compare"] else None
    if cfg.hil and guest.needs_vm(args.vm, "socketcan", cfg.hil_channel):
        return _in_guest(args, cfg, jobs, cache_dir, out_dir, argv)
    _remove_stale_report(out_dir)  # before the runs: a recording left from an earlier run must not be linked
    res = run_compare(cfg, workers=jobs, cache_dir=cache_dir, argv=argv, report_dir=out_dir)
    files = write_report(res, out_dir)
    if args.result_file is not None:  # inside the guest: the host prints the summary
        args.result_file.write_text(json.dumps(finite(res.doc)))
        return 0
    return _summary(args, finite(res.doc), files)


def _remove_stale_report(out_dir: Path) -> None:
    """The figures, recordings and report files of an earlier run in ``out_dir`` (so none survives this one)."""
    for name in ("report.md", "report.html", "compare.json"):
        (out_dir / name).unlink(missing_ok=True)
    for sub, pattern in (("figures", "*.png"), (RECORDINGS, "hil-*.mcap")):
        if (out_dir / sub).is_dir():
            for f in (out_dir / sub).glob(pattern):
                f.unlink()


def _in_guest(args: argparse.Namespace, cfg: CompareConfig, jobs: int, cache_dir: Path | None, out_dir: Path,
              argv: list[str] | None) -> int:  # fmt: skip
    """Everything but the firmware over CAN here (cached), then the same command in the vcan guest."""
    if cache_dir is None:  # --no-cache: a throw-away cache carries the host's runs to the guest
        with tempfile.TemporaryDirectory(prefix="twmr-compare-cache-") as tmp:
            return _in_guest(args, cfg, jobs, Path(tmp), out_dir, argv)
    print("twmr: compare: the variants without CAN run here first; the guest then reads them from the cache",
          file=sys.stderr)  # fmt: skip
    run_compare(dataclasses.replace(cfg, hil=False), workers=jobs, cache_dir=cache_dir, argv=argv)
    given = [a for a in (argv[2:] if argv else []) if a != "--no-cache"]  # the guest reads the host's runs
    guest_argv = [*guest.strip_options(given, ("--vm", "--result-file", "--out", "--jobs", "--json", "--cache")),
                  "--jobs", "1", "--cache", str(cache_dir.resolve())]  # fmt: skip
    out_dir.parent.mkdir(parents=True, exist_ok=True)  # --out DIR of a report command may be created
    doc = guest.run_command_in_guest("compare", guest_argv, {}, folders={"--out": out_dir})
    files = {k: str(out_dir / Path(v).name) for k, v in (doc.get("files") or {}).items() if k != "figure_list"}
    return _summary(args, doc, files)


def _summary(args: argparse.Namespace, doc: dict, files: dict[str, str]) -> int:
    hil = doc.get("hil") or {}
    if not hil.get("available"):
        print(f"twmr: warning: the firmware-over-CAN variant was skipped: {hil.get('reason')}", file=sys.stderr)
    else:
        for name, entry in (doc.get("scenarios") or {}).items():
            h = (entry.get("variants") or {}).get("hil") or {}
            if h.get("status") in ("failed", "skipped"):
                print(f"twmr: warning: the firmware-over-CAN run of {name} {h['status']}: {h.get('reason')}",
                      file=sys.stderr)  # fmt: skip
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    res_doc = doc
    for key in ("ts", "q", "firmware"):
        line = res_doc["analysis"]["sentences"].get(key)
        if line:
            print(f"- {line}")
    r = res_doc["runs"]
    print(
        f"runs: {r['total']} ({r['computed']} computed, {r['cached']} cached) on {r['workers']} worker(s), "
        f"{r['wall_s']:.1f} s"
    )
    out_dir = Path(args.out)  # the document names recordings relative to it
    for r in doc.get("recordings") or []:
        if r["notable"]:
            print(f"notable: {r['scenario']} over CAN: {r['notable']}; recording {out_dir / r['recording']}")
    recs = doc.get("recordings") or []
    if recs:
        print(f"recordings: {len(recs)} firmware-over-CAN run(s) in {out_dir / RECORDINGS} (open in Foxglove; "
              f"'twmr replay FILE' re-checks one)")  # fmt: skip
    print(f"report: {files['html']} (and {files['markdown']}); numbers: {files['json']}")
    print_written([files["html"], files["markdown"], files["json"], files["figures"]])
    return 0
