"""The course on sensors with every sensor figure doubled (issue 15's noisier-sensor check).

Runs the controlled machine over the shipped ``course`` with the machine file
``examples/noisy_sensors_machine.toml`` (the default machine, its ``[sensors]``
doubled) on the engine given (``kinematic`` or ``mujoco``) and prints the
targets' metrics as JSON, one line per sensor-noise seed given (default the
scenario's): ``python scripts/noisy_sensors_course.py mujoco 0 1 2``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from quadcrawler.control.closed_loop import control_config, run_closed_loop
from quadcrawler.control.metrics import estimator_metrics, run_metrics
from quadcrawler.machine import load_machine
from quadcrawler.scenario import load_scenario

KEYS = ("roll_rms_deg", "roll_max_deg", "pitch_rms_deg", "pitch_max_deg",
        "estimator_roll_error_rms_deg", "estimator_pitch_error_rms_deg",
        "estimator_nees_in_band", "yaw_rate_error_rms_deg_s", "yaw_rate_error_rms_turn_deg_s")


def main(engine: str, seed: int | None = None) -> dict:
    machine = load_machine(Path(__file__).parents[1] / "examples" / "noisy_sensors_machine.toml")
    scenario = dataclasses.replace(load_scenario("course"), machine=machine)
    config = control_config(scenario)
    if seed is not None:
        config = dataclasses.replace(config, seed=seed)
    run = run_closed_loop(scenario, engine, config)
    out = run_metrics(run, machine) | estimator_metrics(run)
    return ({"engine": engine, "seed": config.seed} | {k: round(out[k], 4) for k in KEYS}
            | {"safe_state_events": len(run.safe_events)})


if __name__ == "__main__":
    engine = sys.argv[1] if len(sys.argv) > 1 else "mujoco"
    for s in [int(a) for a in sys.argv[2:]] or [None]:
        print(json.dumps(main(engine, s)), flush=True)
