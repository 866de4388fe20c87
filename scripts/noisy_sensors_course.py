"""The course on sensors with every sensor figure doubled (issue 15's noisier-sensor check).

Runs the controlled machine over the shipped ``course`` with the machine file
``examples/noisy_sensors_machine.toml`` (the default machine, its ``[sensors]``
doubled) on the engine given (``kinematic`` or ``mujoco``) and prints the
targets' metrics as JSON: ``python scripts/noisy_sensors_course.py mujoco``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from quadcrawler.control.closed_loop import run_closed_loop
from quadcrawler.control.metrics import estimator_metrics, run_metrics
from quadcrawler.machine import load_machine
from quadcrawler.scenario import load_scenario

KEYS = ("roll_rms_deg", "roll_max_deg", "pitch_rms_deg", "pitch_max_deg",
        "estimator_roll_error_rms_deg", "estimator_pitch_error_rms_deg",
        "estimator_nees_in_band", "yaw_rate_error_rms_deg_s", "yaw_rate_error_rms_turn_deg_s")


def main(engine: str) -> dict:
    machine = load_machine(Path(__file__).parents[1] / "examples" / "noisy_sensors_machine.toml")
    scenario = dataclasses.replace(load_scenario("course"), machine=machine)
    run = run_closed_loop(scenario, engine)
    out = run_metrics(run, machine) | estimator_metrics(run)
    return {k: out[k] for k in KEYS} | {"safe_state_events": len(run.safe_events)}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1] if len(sys.argv) > 1 else "mujoco"), indent=1))
