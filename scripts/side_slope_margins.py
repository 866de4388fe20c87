"""Static margin on a side slope, patch against axle support (docs/control.md, "Stability").

The default machine at alpha = 60 deg on a slope falling to the right, the platform
parallel to the slope and levelled, as the controller sees it (``controller_inputs`` of
an estimate on that slope).

    python scripts/side_slope_margins.py
"""

import math

import numpy as np

from quadcrawler import load_machine
from quadcrawler.control.estimator import estimate_from
from quadcrawler.control.reference_step import controller_inputs
from quadcrawler.stability.fast import stability_margins


def main() -> None:
    m = load_machine("default")
    alpha = np.radians([60.0] * 4)
    height = 0.4 + 1.2 * math.sin(math.radians(60.0)) + 0.3  # {B} over the ground, normal
    print("slope  | parallel: patch axle roll_over_deg | levelled: patch axle roll_over_deg")
    for deg in (0, 10, 20, 24, 25, 26, 27, 28, 30, 31, 31.4, 31.6, 31.8, 32, 33, 34):
        th = math.radians(deg)
        n = np.array([0.0, -math.sin(th), math.cos(th)])  # the ground falls to the right
        out = []
        for roll in (th, 0.0):  # platform parallel to the ground / levelled
            est = estimate_from(0.0, roll, 0.0, height, alpha, support_normal_h=n)
            st, ground, _ = controller_inputs(m, est)
            a = stability_margins(m, st, ground, support="patch")
            b = stability_margins(m, st, ground, support="axle")
            out += [a.static_margin_m, b.static_margin_m, math.degrees(b.roll_over_margin_rad)]
        print(f"{deg:5.1f}  | {out[0]:.3f} {out[1]:.3f} {out[2]:6.2f} "
              f"| {out[3]:.3f} {out[4]:.3f} {out[5]:6.2f}")


if __name__ == "__main__":
    main()
