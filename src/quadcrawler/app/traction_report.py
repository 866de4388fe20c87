"""The tractive performance written out: the terminal table, the plot, ``traction.json``.

``quadcrawler traction MACHINE --soil SOIL --out DIR``: computed by
:func:`quadcrawler.verification.traction.traction_performance`; :func:`format_traction`
makes its terminal table and :func:`write_traction` its run folder (``traction.json``,
``drawbar.png``), written atomically.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .._pyplot import pyplot
from ..errors import InputError
from ..soil import Soil
from ..verification.traction import TractionPerformance, closed_form_drawbar
from .output import atomic_output_dir, write_json

__all__ = ["format_traction", "read_soil", "write_traction"]


def read_soil(value: str) -> Soil:
    """A named soil, or a TOML file whose ``[terrain]`` has ``soil = NAME`` or a
    ``[terrain.soil]`` table (validated; a bad value raises
    :class:`~quadcrawler.errors.InputError` naming the file and key)."""
    from .._files import read_toml
    from .._validate import Table
    from ..soil import NAMED_SOILS, soil_from_terrain_table

    if value in NAMED_SOILS:
        return NAMED_SOILS[value]
    path = Path(value)
    if not path.is_file():
        raise InputError(f"expected one of {', '.join(NAMED_SOILS)} or a TOML file with a "
                         "[terrain.soil] table", file="<argument>", key="--soil", value=value)
    data = read_toml(path)
    top = Table(data, str(path))
    soil = soil_from_terrain_table(top.table("terrain", required=True))
    if soil.rigid:
        raise InputError("the traction test needs a soil, not rigid ground", file=path,
                         key="terrain.soil", value="rigid")
    return soil


def format_traction(tp: TractionPerformance) -> str:
    """The tractive performance as a plain-text table."""
    lines = [f"traction: {tp.machine} on {tp.soil.name}",
             "  slip   drawbar kN  closed kN   error   thrust kN  efficiency"]
    for p, d in zip(tp.points, tp.closed_drawbar_N, strict=True):
        lines.append(f"  {p.slip:5.3f}  {p.drawbar_N / 1e3:9.2f}  {d / 1e3:9.2f}  "
                     f"{100 * (p.drawbar_N / d - 1):+6.2f} %  {p.thrust_N / 1e3:9.2f}  "
                     f"{tp.efficiency(p):9.3f}")
    sink = np.mean([p.sinkage_m for p in tp.points]) if tp.points else math.nan
    lines.append(f"  sinkage {1e3 * sink:.2f} mm (closed form {1e3 * tp.sinkage_closed_m:.2f} mm), "
                 f"motion resistance {tp.motion_resistance_N / 1e3:.2f} kN")
    plant = ("" if math.isnan(tp.gradeability_plant_deg)
             else f", plant {tp.gradeability_plant_deg:.2f} deg")
    lines.append(f"  gradeability: closed form {tp.gradeability_closed_deg:.2f} deg "
                 f"({tp.gradeability_limit} limit){plant}")
    return "\n".join(lines) + "\n"


def _plot(tp: TractionPerformance, machine: Any, out: Path) -> Path:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    i = np.linspace(0.005, 0.6, 120)
    dp = np.array([closed_form_drawbar(tp.soil, machine, x)[2] for x in i])
    th = np.array([closed_form_drawbar(tp.soil, machine, x)[0] for x in i])
    axes[0].plot(100 * i, dp / 1e3, label="closed form (uniform pressure)")
    axes[0].plot([100 * p.slip for p in tp.points], [p.drawbar_N / 1e3 for p in tp.points],
                 "o", label="plant")
    axes[0].set_xlabel("slip, %")
    axes[0].set_ylabel("drawbar pull, kN")
    axes[0].legend(fontsize=8)
    axes[1].plot(100 * i, dp * (1 - i) / th, label="closed form")
    axes[1].plot([100 * p.slip for p in tp.points], [tp.efficiency(p) for p in tp.points], "o",
                 label="plant")
    axes[1].set_xlabel("slip, %")
    axes[1].set_ylabel("tractive efficiency DP V / (F r omega)")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"{tp.machine} on {tp.soil.name}")
    fig.tight_layout()
    path = out / "drawbar.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_traction(tp: TractionPerformance, out_dir: str | Path) -> dict[str, Any]:
    """Write ``traction.json`` and ``drawbar.png`` into ``out_dir`` (atomically)."""
    from ..machine import load_machine

    data = tp.as_dict()
    with atomic_output_dir(out_dir) as tmp:
        data["plots"] = [_plot(tp, load_machine(tp.machine), tmp).name]
        write_json(tmp / "traction.json", data)
    return data
