"""The campaign's bookkeeping on the host (no CAN): torque-direction rows, the drop-limit spec, the table."""

from __future__ import annotations

from twmr.hil import campaign as faults


def test_torque_direction_rows_use_the_torque_target_of_each_kind():
    kinds = {spec.split("[")[0] for _k, _r, spec in faults.FULL_MATRIX if "[torque]" in spec and "masq" not in spec}
    assert kinds == {"drop", "burst", "delay", "corrupt"}
    assert {spec.split("[")[0] for _k, _r, spec in faults.QUICK_MATRIX if "[torque]" in spec} >= {"drop", "corrupt"}


def test_rows_the_parser_refuses_are_skipped_with_their_reason():
    heard: list[tuple[str, str]] = []
    rows = faults.runnable(faults.QUICK_MATRIX, lambda spec, why: heard.append((spec, why)))
    assert len(rows) + len(heard) == len(faults.QUICK_MATRIX)
    assert all(why and spec in why for spec, why in heard)  # the parser's one line names the item
    assert all(faults.spec_supported(r[2]) is None for r in rows)
    assert ("none", "-", "drop=0") in rows


def test_the_drop_limit_loses_every_frame_kind_the_parser_takes():
    spec = faults.drop_limit_spec(0.02)
    assert spec.startswith("drop[all]=0.02@1ms-")  # the run's ENABLE at t = 0 is not dropped
    assert ("drop[torque]=0.02" in spec) == (faults.spec_supported("drop[torque]=0.02@1ms-") is None)
    assert len(faults.LIMIT_SEEDS) == 5


def test_the_table_has_the_actuator_columns():
    cell = faults.Cell("drop", "2 %", "drop[torque]=0.02", "case3-matched", 5.0, 1,
                       report={"torque_lost": 7, "actuator_timeouts": 1, "host_rejects": {"bad_crc": 2}})  # fmt: skip
    row = cell.row()
    assert (row["torque_lost"], row["actuator_timeouts"], row["torque_rejected_by_host"]) == (7, 1, 2)
    md = faults.markdown_table([cell])
    assert md.splitlines()[0].endswith("| host rejects | torque frames lost | actuator timeouts |")
    assert md.splitlines()[2].endswith("| 2 | 7 | 1 |")


def test_the_bisection_finds_the_edge_of_a_monotone_grid_in_log_probes():
    grid = faults.DROP_GRID
    for edge in range(len(grid) + 1):  # grid[:edge] pass, grid[edge:] fail
        probes: list[float] = []

        def passes(v: float, edge: int = edge, probes: list[float] = probes) -> bool:
            probes.append(v)
            return grid.index(v) < edge

        ok, bad = faults.bisect_grid(grid, passes)
        assert ok == (grid[edge - 1] if edge else None) and bad == (grid[edge] if edge < len(grid) else None)
        assert len(probes) <= len(grid).bit_length() < len(grid)


def test_every_frame_kind_has_its_drop_search_and_the_table_names_the_first_failure():
    targets = {t for _what, ts in faults.LIMIT_GROUPS for t in ts}
    assert {"all", "torque", "sensors", "clock"} <= targets
    lim = faults.Limit("drop: sensors", 5.0, "case3-matched", 0.03, 0.04, runs=[{}], first_failure="seed 4: WATCHDOG")
    md = faults.limits_table([lim], {5.0: (50.0, 55.0)})
    assert "| 5 | case3-matched | drop: sensors | 3 % | 4 % | seed 4: WATCHDOG | 1 |" in md
    assert "| 50 ms | 55 ms |" in md
    row = {"seed": 4, "ts_ms": 5.0, "steps": 71, "fault": "WATCHDOG", "fault_t_s": 0.3, "balance_held": False,
           "mismatches": 0}  # fmt: skip
    assert faults.cell_failure(row) == "seed 4: WATCHDOG at t = 0.300 s"
    assert faults.cell_failure({**row, "fault": None, "fault_t_s": None}) == "seed 4: lost balance at t = 0.355 s"
