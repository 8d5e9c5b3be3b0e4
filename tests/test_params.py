"""The parameter table: names, Table-3 defaults, validated changes, .params files, the README table."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ground.config import Gains, check_stability_condition, load_gains
from mavlink_bridge.params import (
    FORM_L,
    MAV_PARAM_TYPE_REAL32,
    PARAM_ID_LEN,
    ParamFileError,
    ParamTable,
)
from ycable.tools.param_docs import markdown_table

# Table 3 of the paper: channel -> (k_p, k_d, alpha, beta, T*); epsilon = 1, l1 = l2 = 100
TABLE_3 = {
    "X": (3.0, 2.0, 5.0, 5.0, 1.0),
    "Y": (3.0, 2.0, 5.0, 5.0, 1.0),
    "Z": (0.5, 1.0, 5.0, 5.0, 0.04),
    "PSI": (3.0, 2.0, 5.0, 5.0, 1.0),
    "PHI": (20.0, 20.0, None, None, 0.05),
    "THETA": (20.0, 20.0, None, None, 0.05),
}
TABLE_3_EPSILON = 1.0
TABLE_3_LSO = 100.0


@pytest.fixture
def gains() -> Gains:
    return load_gains()


@pytest.fixture
def table(gains: Gains) -> ParamTable:
    return ParamTable(gains, 1)


def test_every_table3_gain_appears_with_its_default(table: ParamTable) -> None:
    for ch, (kp, kd, alpha, beta, t_star) in TABLE_3.items():
        assert table.get(f"{ch}_KP") == kp
        assert table.get(f"{ch}_KD") == kd
        assert table.get(f"{ch}_TSTAR") == t_star
        if alpha is None:  # the eta channels have no cooperative gains
            assert f"{ch}_ALPHA" not in table and f"{ch}_BETA" not in table
        else:
            assert table.get(f"{ch}_ALPHA") == alpha
            assert table.get(f"{ch}_BETA") == beta
    assert table.get("UDE_EPS") == TABLE_3_EPSILON
    assert table.get("LSO_L1") == TABLE_3_LSO
    assert table.get("LSO_L2") == TABLE_3_LSO


def test_other_parameters_mirror_the_gains(table: ParamTable, gains: Gains) -> None:
    assert table.get("ATT_REF_W") == gains.att_ref_freq_rad_s
    assert table.get("ATT_REF_ZETA") == gains.att_ref_damping
    assert table.get("RATE_ATT_HZ") == gains.attitude_hz
    assert table.get("RATE_POS_HZ") == gains.position_hz
    assert table.get("MPC_TILTMAX") == pytest.approx(math.degrees(gains.max_tilt_rad), abs=1e-12)
    assert table.get("MPC_THR_MIN") == gains.min_thrust_ratio
    assert table.get("MPC_THR_MAX") == gains.max_thrust_ratio


def test_names_are_short_unique_and_typed(gains: Gains) -> None:
    for vid in (1, 2):
        t = ParamTable(gains, vid)
        names = t.names()
        assert len(names) == len(set(names)) == len(t)
        assert all(0 < len(n) <= PARAM_ID_LEN and n.isascii() and n == n.upper() for n in names)
        assert all(t.spec(n).mav_type == MAV_PARAM_TYPE_REAL32 for n in names)
        assert all(t.spec(n).min <= t.get(n) <= t.spec(n).max for n in names)
        assert [t.index(n) for n in names] == list(range(len(t)))
        assert (FORM_L in t) == (vid == 1)  # only vehicle 1 owns the formation-size reference


def test_a_good_set_changes_the_gains(table: ParamTable, gains: Gains) -> None:
    ok, reason, new = table.set("X_KP", 4.5)
    assert ok and reason == "" and new is not None
    assert new.channels["x"].kp == 4.5 and table.get("X_KP") == 4.5 and table.gains is new
    assert new.channels["y"] == gains.channels["y"] and gains.channels["x"].kp == 3.0  # the old Gains is intact
    ok, _, new = table.set("MPC_TILTMAX", 30)  # degrees in, radians in Gains
    assert ok and new is not None and new.max_tilt_rad == pytest.approx(math.radians(30.0))
    ok, _, new = table.set("UDE_EPS", 2.0)
    assert ok and new is not None and new.ude_time_constant("z") == pytest.approx(0.08)
    check_stability_condition(table.gains)


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        ("X_KP", 2000.0, "out of range"),
        ("X_KP", -1.0, "out of range"),
        ("X_KP", math.nan, "finite"),
        ("X_KD", math.inf, "finite"),
        ("X_KP", "3", "number"),
        ("X_KP", True, "number"),
        ("RATE_ATT_HZ", 100.0, "read-only"),
        ("RATE_POS_HZ", 250.0, "read-only"),
        (FORM_L, 0.8, "read-only"),  # no setter bound: L_d follows the trajectory
        ("NOPE", 1.0, "unknown"),
        (42, 1.0, "unknown"),
        ("X_ALPHA", 0.0, "Stability Condition 1"),
        ("Z_BETA", 0.0, "Stability Condition 1"),
        ("PHI_KD", 0.0, "Stability Condition 1"),
        ("PSI_KP", 0.0, "Stability Condition 1"),
        ("UDE_EPS", 0.05, "loop periods"),  # z: T = 0.05 * 0.04 s = 2 ms, under two position ticks
        ("MPC_TILTMAX", 90.0, "out of range"),
    ],
)
def test_refused_changes_leave_the_value(table: ParamTable, name: object, value: object, why: str) -> None:
    before = {n: table.get(n) for n in table.names()}
    gains_before = table.gains
    ok, reason, new = table.set(name, value)
    assert not ok and new is None
    assert why in reason
    assert table.gains is gains_before
    assert {n: table.get(n) for n in table.names()} == before


def test_form_l_through_bound_hooks(table: ParamTable) -> None:
    requested: list[float] = []
    live = [1.0]

    def set_form_l(v: float) -> tuple[bool, str]:
        requested.append(v)
        live[0] = v
        return True, ""

    table.bind_form_l(lambda: live[0], set_form_l)
    assert not table.is_read_only(FORM_L)
    ok, _, new = table.set(FORM_L, 0.8)
    assert ok and new is None and requested == [0.8] and table.get(FORM_L) == 0.8
    ok, reason, _ = table.set(FORM_L, 1.45)  # beyond the Y cable's reach
    assert not ok and "out of range" in reason and requested == [0.8]
    table.bind_form_l(lambda: 0.9, lambda v: (False, "reference is mid-manoeuvre"))
    ok, reason, _ = table.set(FORM_L, 0.7)
    assert not ok and reason == "reference is mid-manoeuvre" and table.get(FORM_L) == 0.9


def test_save_load_round_trip(tmp_path: Path, gains: Gains) -> None:
    src = ParamTable(gains, 1)
    for name, value in (("X_KP", 4.25), ("UDE_EPS", 0.5), ("MPC_TILTMAX", 30.0), ("LSO_L2", 123.456789012345)):
        assert src.set(name, value)[0]
    path = tmp_path / "v1.params"
    src.save(path)
    lines = [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(lines) == len(src)
    assert all(len(ln.split("\t")) == 5 and ln.split("\t")[4] == str(MAV_PARAM_TYPE_REAL32) for ln in lines)
    dst = ParamTable(gains, 1)
    new = dst.load(path)
    assert new == src.gains and dst.gains == src.gains
    assert {n: dst.get(n) for n in dst.names()} == {n: src.get(n) for n in src.names()}


# each replaces the X_KD line of a good file; "duplicate" adds a second X_KP line instead
BAD_LINES = {
    "out_of_range": "1\t1\tX_KD\t5000\t9",
    "nan": "1\t1\tX_KD\tnan\t9",
    "unknown": "1\t1\tX_KDD\t2\t9",
    "type": "1\t1\tX_KD\t2\t6",
    "fields": "1\t1\tX_KD\t2",
    "malformed": "1\t1\tX_KD\ttwo\t9",
    "stability": "1\t1\tX_KD\t0\t9",
    "duplicate": "1\t1\tX_KP\t3\t9",
}


@pytest.mark.parametrize("case", list(BAD_LINES))
def test_load_of_a_file_with_one_bad_line_applies_nothing(tmp_path: Path, gains: Gains, case: str) -> None:
    src = ParamTable(gains, 1)
    assert src.set("X_KP", 4.0)[0] and src.set("UDE_EPS", 2.0)[0]  # good changes in the same file
    good = tmp_path / "good.params"
    src.save(good)
    lines = good.read_text().splitlines()
    if case == "duplicate":
        lines.append(BAD_LINES[case])
    else:
        lines = [BAD_LINES[case] if "\tX_KD\t" in ln else ln for ln in lines]
    bad = tmp_path / f"{case}.params"
    bad.write_text("\n".join(lines) + "\n")
    dst = ParamTable(gains, 1)
    with pytest.raises(ParamFileError):
        dst.load(bad)
    assert dst.gains is gains
    assert dst.get("X_KP") == 3.0 and dst.get("UDE_EPS") == 1.0


def test_load_checks_the_final_set_not_each_line(tmp_path: Path, gains: Gains) -> None:
    """Thrust bounds moved together: the first line alone breaks min < max, the pair is fine."""
    t = ParamTable(gains, 1)
    assert t.set("MPC_THR_MAX", 0.5)[0]
    assert "below MPC_THR_MAX" in t.check("MPC_THR_MIN", 0.5)[0]  # alone it is refused
    path = tmp_path / "thr.params"
    path.write_text("# moved together\n1\t1\tMPC_THR_MIN\t0.5\t9\n1\t1\tMPC_THR_MAX\t1.0\t9\n")
    new = t.load(path)
    assert (new.min_thrust_ratio, new.max_thrust_ratio) == (0.5, 1.0)


def test_load_ignores_read_only_lines_and_vehicle_2_refuses_form_l(tmp_path: Path, gains: Gains) -> None:
    path = tmp_path / "ro.params"
    path.write_text("1\t1\tRATE_ATT_HZ\t1000\t9\n1\t1\tFORM_L\t0.5\t9\n")
    t1 = ParamTable(gains, 1)
    assert t1.load(path) == gains and t1.get("RATE_ATT_HZ") == gains.attitude_hz
    with pytest.raises(ParamFileError, match="unknown parameter 'FORM_L'"):
        ParamTable(gains, 2).load(path)


def test_markdown_table_documents_every_parameter(gains: Gains) -> None:
    t = ParamTable(gains, 1)
    md = markdown_table(t)
    rows = [r for r in md.splitlines() if r.startswith("| `")]
    assert md.splitlines()[0] == "| name | unit | range | default | meaning |"
    assert [r.split("`")[1] for r in rows] == t.names()
    assert "| `X_KP` | 1/s^2 | [0, 1000] | 3 |" in md
    assert all(r.count("|") == 6 for r in rows)  # no stray pipe breaks a row
