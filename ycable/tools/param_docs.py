"""The parameter tables of docs/ground-station.md, generated from the code.

``python -m ycable.tools.param_docs`` rewrites the text between each pair of markers
``<!-- params:NAME:begin -->`` / ``<!-- params:NAME:end -->``: ``flightstack`` is a flight stack's
table (vehicle 1, which also has FORM_L), ``offboard`` the safety limits an offboard controller adds.
``tests/test_docs.py`` fails when the file differs from what this would write.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from flightstack.attitude_setpoint import THRUST_PX4, SetpointLimits
from ground.config import load_gains, load_vehicle
from ground.offboard_config import load_offboard
from mavlink_bridge.params import FORM_L, ParamTable
from ycable.offboard.gcs_hooks import LiveSettings, offboard_specs

DOC = Path(__file__).resolve().parents[2] / "docs" / "ground-station.md"


def markdown_table(table: ParamTable | None = None) -> str:
    """A parameter table as markdown: name, unit, range, default (configs/gains.toml), meaning."""
    table = table or ParamTable(load_gains(), 1)
    rows = ["| name | unit | range | default | meaning |", "|---|---|---|---|---|"]
    for s in table.specs:
        default = "scenario's L_d" if s.name == FORM_L else f"{table.get(s.name):.6g}"
        meaning = s.description.replace("|", "\\|")
        rows.append(f"| `{s.name}` | {s.unit} | [{s.min:g}, {s.max:g}] | {default} | {meaning} |")
    return "\n".join(rows) + "\n"


def tables() -> dict[str, str]:
    """Each marker name and the markdown table that belongs between its markers."""
    gains, ocfg = load_gains(), load_offboard()
    settings = LiveSettings(SetpointLimits.from_config(ocfg, load_vehicle(), THRUST_PX4), ocfg)
    offboard = ParamTable(gains, 1)
    for spec, get, put in offboard_specs(settings):
        offboard.add_hooked(spec, get, put)
    ofb_rows = markdown_table(offboard).splitlines()
    ofb = "\n".join(ofb_rows[:2] + [r for r in ofb_rows[2:] if r.startswith("| `OFB_")]) + "\n"
    return {"flightstack": markdown_table(ParamTable(gains, 1)), "offboard": ofb}


def render(text: str) -> str:
    """``text`` with every generated table replaced by the current one."""
    for name, table in tables().items():
        pattern = re.compile(rf"(<!-- params:{name}:begin -->\n).*?(<!-- params:{name}:end -->)", re.S)
        if not pattern.search(text):
            raise ValueError(f"{DOC}: no <!-- params:{name}:begin/end --> markers")
        text = pattern.sub(lambda m, t=table: m.group(1) + t + m.group(2), text)
    return text


def main() -> int:
    old = DOC.read_text(encoding="utf-8")
    new = render(old)
    if new != old:
        DOC.write_text(new, encoding="utf-8")
        print(f"updated {DOC}")
    else:
        print(f"{DOC} is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
