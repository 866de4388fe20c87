"""The machine's sensors: a machine file's ``[sensors]`` table as a frozen :class:`SensorSpec`.

Noise figures are 1-sigma values in SI units. The defaults are those of a typical
industrial MEMS IMU and industrial encoders and transducers:

* IMU: **Analog Devices ADIS16470** (data sheet Rev. C, typical values at 25 C):
  gyro angular random walk 0.34 deg/sqrt(h) (noise density
  0.34 / 60 deg/s/sqrt(Hz) = 9.9e-5 rad/s/sqrt(Hz)), in-run bias stability
  8 deg/h (3.9e-5 rad/s), range +-2000 deg/s; accelerometer velocity random walk
  0.037 m/s/sqrt(h) (noise density 0.037 / 60 = 6.2e-4 m/s^2/sqrt(Hz)), in-run
  bias stability 13 ug (1.3e-4 m/s^2), range +-40 g. Sampled at 200 Hz.
* Constant biases (1-sigma turn-on bias, drawn once per run): the residual
  after an installation calibration (the machine parked level, biases
  averaged out), **not** the data sheet's uncalibrated repeatability:
  0.05 deg/s gyro, 0.5 mg accelerometer. An uncalibrated accelerometer bias
  of several mg would tilt the attitude estimate by bias / g (1 mg ~ 0.06 deg),
  and no estimator can separate it from tilt on a machine that does not turn.
* Hip joint angle: a 16-bit single-turn absolute encoder (Kuebler Sendix /
  Heidenhain ECN class): resolution 2 pi / 2^16 rad.
* Cylinder stroke: a magnetostrictive position sensor (MTS Temposonics R
  class): 10 um resolution, 20 um noise.
* Sprocket: an incremental encoder with 4096 counts per sprocket revolution
  (1024 lines, quadrature).
* Chamber pressure: a 400 bar transducer with 0.5 % full-scale accuracy
  (Hydac HDA 4000 class): 0.5 bar noise, range 0..400 bar.
* Track drive torque: each crawler's hydrostatic drive motor (a 350 bar class
  motor with a planetary reduction, about 20 kN m at full pressure) read from
  its two port pressures by transducers of the chamber ones' class (0.25 % of
  full scale, 0.9 bar at about 57 N m per bar): 50 N m noise, range
  +-20 kN m. The controller uses it to take the track thrust's share out of
  the hip loads (:func:`quadcrawler.control.estimator.crawler_loads`).

All channels are sampled together at ``imu_rate_hz``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from ._validate import Table

__all__ = ["BUS_ATTITUDES", "SENSOR_KEYS", "SensorSpec", "sensor_spec_from_table"]

BUS_ATTITUDES = ("off", "ssi2")
"""Values of ``bus_attitude``: ``"ssi2"`` has the ECU send the IMU's tilt as the standard
J1939 slope-sensor message SSI2 (PGN 61481; docs/hardware.md)."""


@dataclass(frozen=True)
class SensorSpec:
    """Sensor parameters of a machine (all 1-sigma, SI units; see the module docstring).

    Attributes
    ----------
    imu_rate_hz : float, Hz
        Sample rate of every channel.
    gyro_noise_density : float, rad/s/sqrt(Hz)
        White rate noise (angular random walk); per sample
        ``gyro_noise_density * sqrt(imu_rate_hz)``.
    gyro_bias_instability : float, rad/s
        Stationary 1-sigma of the slowly varying bias (first-order Gauss-Markov).
    gyro_bias_time_constant : float, s
        Correlation time of that Gauss-Markov bias.
    gyro_bias : float, rad/s
        1-sigma of the constant (turn-on) bias, drawn once per run and axis.
    gyro_range : float, rad/s
        Full scale: readings saturate there; a larger |reading| is invalid.
    accel_noise_density : float, m/s^2/sqrt(Hz)
        White noise (velocity random walk).
    accel_bias_instability : float, m/s^2
        Stationary 1-sigma of the Gauss-Markov bias.
    accel_bias_time_constant : float, s
    accel_bias : float, m/s^2
        1-sigma of the constant (turn-on) bias, drawn once per run and axis.
    accel_range : float, m/s^2
    hip_encoder_resolution : float, rad
        Quantisation step of the hip angle encoders.
    stroke_resolution : float, m
        Quantisation step of the cylinder stroke sensors.
    stroke_noise : float, m
        White noise of the stroke sensors.
    sprocket_counts_per_rev : int
        Encoder counts per sprocket revolution (angle step 2 pi / counts).
    pressure_noise : float, Pa
        White noise of the chamber pressure transducers.
    pressure_range : float, Pa
        Full scale of the transducers (readings outside [0, range] are invalid).
    drive_torque_noise : float, N m
        White noise of each track drive's torque reading (from its motor's port
        pressures).
    drive_torque_range : float, N m
        Full scale of that reading (|reading| beyond it is invalid).
    bus_attitude : str
        ``"off"`` (default) or ``"ssi2"``: on the bus, the ECU also sends the IMU's
        accelerometer tilt as the J1939 slope-sensor message SSI2 (PGN 61481), as an
        off-the-shelf inclinometer does (the ECU emulator of the hardware layer).
    """

    imu_rate_hz: float = 200.0
    gyro_noise_density: float = math.radians(0.34) / 60.0
    gyro_bias_instability: float = math.radians(8.0) / 3600.0
    gyro_bias_time_constant: float = 100.0
    gyro_bias: float = math.radians(0.05)
    gyro_range: float = math.radians(2000.0)
    accel_noise_density: float = 0.037 / 60.0
    accel_bias_instability: float = 13e-6 * 9.80665
    accel_bias_time_constant: float = 100.0
    accel_bias: float = 0.5e-3 * 9.80665
    accel_range: float = 40.0 * 9.80665
    hip_encoder_resolution: float = 2.0 * math.pi / 2**16
    stroke_resolution: float = 1e-5
    stroke_noise: float = 2e-5
    sprocket_counts_per_rev: int = 4096
    pressure_noise: float = 0.5e5
    pressure_range: float = 400e5
    drive_torque_noise: float = 50.0
    drive_torque_range: float = 2.0e4
    bus_attitude: str = "off"

    @property
    def dt(self) -> float:
        """Sample period, s."""
        return 1.0 / self.imu_rate_hz

    def scaled(self, factor: float) -> SensorSpec:
        """The same sensors with every noise, bias and resolution figure times ``factor``.

        Encoder resolutions coarsen likewise (``sprocket_counts_per_rev`` is
        divided by ``factor``); rates and ranges are kept.
        """
        out = {name: getattr(self, name) * factor for name in _NOISE_KEYS}
        out["sprocket_counts_per_rev"] = max(1, round(self.sprocket_counts_per_rev / factor))
        return replace(self, **out)


_NOISE_KEYS = (
    "gyro_noise_density", "gyro_bias_instability", "gyro_bias",
    "accel_noise_density", "accel_bias_instability", "accel_bias",
    "hip_encoder_resolution", "stroke_resolution", "stroke_noise", "pressure_noise",
    "drive_torque_noise",
)

SENSOR_KEYS = frozenset(f.name for f in fields(SensorSpec))
"""Keys of the ``[sensors]`` table (the attribute names of :class:`SensorSpec`)."""

# key -> (validation, upper bound or None): a bound keeps a value physical
_BOUNDS: dict[str, tuple[str, float | None]] = {
    "imu_rate_hz": ("positive", 10_000.0),
    "gyro_noise_density": ("nonnegative", 1.0),
    "gyro_bias_instability": ("nonnegative", 1.0),
    "gyro_bias_time_constant": ("positive", 1e7),
    "gyro_bias": ("nonnegative", 1.0),
    "gyro_range": ("positive", 1e3),
    "accel_noise_density": ("nonnegative", 10.0),
    "accel_bias_instability": ("nonnegative", 10.0),
    "accel_bias_time_constant": ("positive", 1e7),
    "accel_bias": ("nonnegative", 10.0),
    "accel_range": ("positive", 1e4),
    "hip_encoder_resolution": ("positive", 0.1),
    "stroke_resolution": ("positive", 0.01),
    "stroke_noise": ("nonnegative", 0.01),
    "pressure_noise": ("nonnegative", 1e7),
    "pressure_range": ("positive", 1e9),
    "drive_torque_noise": ("nonnegative", 1e6),
    "drive_torque_range": ("positive", 1e8),
}


def sensor_spec_from_table(t: Table) -> SensorSpec:
    """Read and validate a ``[sensors]`` table; absent keys take the defaults.

    Raises
    ------
    InputError
        On an unknown key, a non-number, a non-finite, negative or
        out-of-range value (the message names the file, the key and the value).
    """
    t.check_known(SENSOR_KEYS)
    default = SensorSpec()
    values: dict[str, float | int] = {}
    for name, (kind, high) in _BOUNDS.items():
        values[name] = t.number(
            name, getattr(default, name), positive=kind == "positive",
            nonnegative=kind == "nonnegative", high=high,
        )
    counts = t.raw("sprocket_counts_per_rev", default.sprocket_counts_per_rev)
    if not isinstance(counts, int) or isinstance(counts, bool) or not 1 <= counts <= 2**31:
        raise t.error(
            "sprocket_counts_per_rev", "must be an integer from 1 to 2^31", counts
        )
    values["sprocket_counts_per_rev"] = counts
    attitude = t.raw("bus_attitude", default.bus_attitude)
    if attitude not in BUS_ATTITUDES:
        raise t.error("bus_attitude", f"must be one of {', '.join(map(repr, BUS_ATTITUDES))}",
                      attitude)
    values["bus_attitude"] = attitude
    if values["gyro_range"] <= 5.0 * values["gyro_bias"]:  # type: ignore[operator]
        raise t.error("gyro_range", "must exceed five times gyro_bias", values["gyro_range"])
    if values["accel_range"] <= 9.80665:  # type: ignore[operator]
        raise t.error("accel_range", "must exceed 1 g (9.80665 m/s^2)", values["accel_range"])
    return SensorSpec(**values)  # type: ignore[arg-type]
