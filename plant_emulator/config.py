"""Typed configuration of the emulated bench (paper §4, Fig. 7), loadable from TOML.

The bench is two LinMot PS01-37x120 linear motors rigidly coupled on one axis, each driven by a LinMot
E2010-VF servo drive that closes the current loop; the position is read from a 1 µm incremental encoder
and the PC loop runs at Ts = 500 µs (paper §4). Those four facts come from the paper. No PS01-37x120 or
E2010 datasheet figure could be found in the reference corpora, so every motor/drive number below that is
not one of those facts is marked ``ASSUMPTION`` next to its value: a plausible figure for this motor class,
not a datasheet value.

A TOML file overrides any subset of the defaults::

    period_ns = 500000
    [axis]
    moving_mass_kg = 1.2
    [drive_a]
    peak_current_ma = 6000

Unknown sections or keys are rejected with :class:`ConfigError` naming the offending key, except the
tables of the other services sharing the run's file (``rc-hil up --config``: :data:`SERVICE_TABLES`), which
:func:`load_config` leaves to them.
``plant_emulator/bench.toml`` spells out every default, marked fact or assumption (a test keeps it equal
to the defaults).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from protocols.errors import ConfigError
from protocols.toml_tables import UNKNOWN_KEY_IN_TABLE, build_dataclass, read_toml

SERVICE_TABLES = frozenset({"controller", "disturbance"})
"""Top-level tables of the shared run file read by the controller and disturbance services, not the bench."""


def _require(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"{name}: {message}")


def _finite(value: float, name: str) -> None:
    _require(math.isfinite(value), name, f"must be finite, got {value!r}")


@dataclass(frozen=True)
class AxisConfig:
    """Mechanics of the one rigid moving part: both sliders plus the coupling (paper Fig. 7).

    Parameters
    ----------
    moving_mass_kg
        Total moving mass. ASSUMPTION: two PL01-20-type sliders (~0.5-0.75 kg each: a 20 mm tube of
        magnets, ~2.4 g/mm) plus the rigid coupling between them (Fig. 7: a steel bracket with its
        screws, ~2 kg), 3.5 kg in all; not a datasheet figure. It was 1.0 kg: with the paper's load
        damping c = 100 N·s/m so light an axis makes every position loop with ω_c ≈ 63 rad/s overdamped
        (phase ≈ -57° at 63 rad/s), and RC at T = 0.05 s then converges instead of diverging as in the
        paper (§4); see ``services.controller.core.ControllerConfig``.
    viscous_friction_n_s_per_m
        Viscous friction coefficient of the plain slide bearings. ASSUMPTION: 5 N·s/m.
    coulomb_friction_n
        Coulomb (dry) friction of both stators' bearings together. ASSUMPTION: 2 N.
    stroke_min_m, stroke_max_m
        Mechanical end stops (absolute encoder frame). ASSUMPTION: -0.04..0.14 m, chosen so the paper's
        0..0.1 m motion sits comfortably inside; not the PS01-37x120 catalogue stroke.
    initial_position_m, initial_velocity_m_s
        State at sample 0.
    """

    moving_mass_kg: float = 3.5  # was 1.0: too light for the paper's T = 0.05 s divergence (docstring)
    viscous_friction_n_s_per_m: float = 5.0
    coulomb_friction_n: float = 2.0
    stroke_min_m: float = -0.04
    stroke_max_m: float = 0.14
    initial_position_m: float = 0.0
    initial_velocity_m_s: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _finite(getattr(self, f.name), f"axis.{f.name}")
        _require(self.moving_mass_kg > 0.0, "axis.moving_mass_kg", "must be > 0")
        _require(self.viscous_friction_n_s_per_m >= 0.0, "axis.viscous_friction_n_s_per_m", "must be >= 0")
        _require(self.coulomb_friction_n >= 0.0, "axis.coulomb_friction_n", "must be >= 0")
        _require(self.stroke_min_m < self.stroke_max_m, "axis.stroke_min_m", "must be < axis.stroke_max_m")
        _require(
            self.stroke_min_m <= self.initial_position_m <= self.stroke_max_m,
            "axis.initial_position_m",
            "must lie between the end stops",
        )


@dataclass(frozen=True)
class MotorConfig:
    """One linear motor (stator) acting on the common axis.

    Parameters
    ----------
    force_constant_n_per_a
        Force per ampere of phase current, F = K_f · i. ASSUMPTION: 17 N/A, typical of the 37 mm LinMot
        P01 class; not a datasheet figure.
    """

    _SECTION: ClassVar[str] = "motor"

    force_constant_n_per_a: float = 17.0

    def __post_init__(self) -> None:
        _finite(self.force_constant_n_per_a, "motor.force_constant_n_per_a")
        _require(self.force_constant_n_per_a > 0.0, "motor.force_constant_n_per_a", "must be > 0")


@dataclass(frozen=True)
class DriveConfig:
    """One E2010-style servo drive: current loop, protections and command watchdog.

    Parameters
    ----------
    peak_current_ma
        Saturation of the current loop. ASSUMPTION: 8000 mA (peak force 8 A × 17 N/A = 136 N).
    continuous_current_ma
        Current the I²t model allows indefinitely. ASSUMPTION: 2500 mA.
    current_loop_bandwidth_hz
        -3 dB bandwidth of the first-order current-loop response. ASSUMPTION: 1000 Hz.
    i2t_time_constant_s
        Thermal time constant of the I²t filter. ASSUMPTION: 2 s.
    i2t_warning_fraction
        Fraction of the I²t limit at which the warning bit is raised.
    watchdog_samples
        Consecutive samples without a valid command after which the drive faults (COMMAND_WATCHDOG).
    position_limit_min_m, position_limit_max_m
        Permitted position range; leaving it (and moving further out) while enabled faults the drive with
        POSITION_OUT_OF_STROKE. Inside the mechanical end stops by default.
    """

    _SECTION: ClassVar[str] = "drive"

    peak_current_ma: int = 8000
    continuous_current_ma: int = 2500
    current_loop_bandwidth_hz: float = 1000.0
    i2t_time_constant_s: float = 2.0
    i2t_warning_fraction: float = 0.8
    watchdog_samples: int = 20
    position_limit_min_m: float = -0.03
    position_limit_max_m: float = 0.13

    def __post_init__(self) -> None:
        _require(self.peak_current_ma > 0, "drive.peak_current_ma", "must be > 0")
        _require(
            0 < self.continuous_current_ma <= self.peak_current_ma,
            "drive.continuous_current_ma",
            "must be in (0, drive.peak_current_ma]",
        )
        for name in ("current_loop_bandwidth_hz", "i2t_time_constant_s", "i2t_warning_fraction"):
            _finite(getattr(self, name), f"drive.{name}")
        _require(self.current_loop_bandwidth_hz > 0.0, "drive.current_loop_bandwidth_hz", "must be > 0")
        _require(self.i2t_time_constant_s > 0.0, "drive.i2t_time_constant_s", "must be > 0")
        _require(0.0 < self.i2t_warning_fraction < 1.0, "drive.i2t_warning_fraction", "must be in (0, 1)")
        _require(self.watchdog_samples >= 1, "drive.watchdog_samples", "must be >= 1")
        _finite(self.position_limit_min_m, "drive.position_limit_min_m")
        _finite(self.position_limit_max_m, "drive.position_limit_max_m")
        _require(
            self.position_limit_min_m < self.position_limit_max_m,
            "drive.position_limit_min_m",
            "must be < drive.position_limit_max_m",
        )


@dataclass(frozen=True)
class EncoderConfig:
    """Incremental encoder integrated in the stator.

    Parameters
    ----------
    metres_per_count
        Encoder scale: 1 µm per count (paper §4: "resolution of 1 µm", a fact).
    noise_std_counts
        Standard deviation of additive Gaussian noise, in counts, before quantisation (0: ideal).
    noise_seed
        Seed of the noise generator (``numpy.random.default_rng``).
    """

    metres_per_count: float = 1.0e-6
    noise_std_counts: float = 0.0
    noise_seed: int = 0

    def __post_init__(self) -> None:
        _finite(self.metres_per_count, "encoder.metres_per_count")
        _finite(self.noise_std_counts, "encoder.noise_std_counts")
        _require(self.metres_per_count > 0.0, "encoder.metres_per_count", "must be > 0")
        _require(self.noise_std_counts >= 0.0, "encoder.noise_std_counts", "must be >= 0")
        _require(self.noise_seed >= 0, "encoder.noise_seed", "must be >= 0")


@dataclass(frozen=True)
class TimingConfig:
    """Node timing: the real-time schedule's spin window and the lockstep bounded wait.

    Parameters
    ----------
    spin_ns
        Normal scheduling policy only: the real-time loop sleeps until this long before each deadline,
        then busy-waits to it (a precise wake-up bought with CPU). Never under SCHED_FIFO/RR, where the
        kernel wakes a sleeper on time and a spinning real-time task only takes CPU from its peers.
        Default 0: sleep to the deadline.
    lockstep_timeout_s
        Lockstep: longest wait for both commands of a sample before it is counted as missed.
    """

    spin_ns: int = 0
    lockstep_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        _require(self.spin_ns >= 0, "timing.spin_ns", "must be >= 0")
        _finite(self.lockstep_timeout_s, "timing.lockstep_timeout_s")
        _require(self.lockstep_timeout_s > 0.0, "timing.lockstep_timeout_s", "must be > 0")


@dataclass(frozen=True)
class EmulatorConfig:
    """Everything the plant emulator needs: sample period, integration, axis, two motors and drives.

    Parameters
    ----------
    period_ns
        Sample period Ts; paper §4: 500 µs.
    substeps
        Internal integration sub-steps per sample: each is solved exactly, and friction reversals and
        end-stop impacts are resolved to one sub-step.
    """

    period_ns: int = 500_000
    substeps: int = 10
    axis: AxisConfig = field(default_factory=AxisConfig)
    motor_a: MotorConfig = field(default_factory=MotorConfig)
    motor_b: MotorConfig = field(default_factory=MotorConfig)
    drive_a: DriveConfig = field(default_factory=DriveConfig)
    drive_b: DriveConfig = field(default_factory=DriveConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)

    def __post_init__(self) -> None:
        _require(self.period_ns > 0, "period_ns", "must be > 0")
        _require(self.substeps >= 1, "substeps", "must be >= 1")

    @property
    def period_s(self) -> float:
        """Sample period Ts in seconds."""
        return self.period_ns * 1e-9

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict of every field (for ``--check-config`` JSON output)."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> EmulatorConfig:
        """Copy with top-level fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def _name_the_table(cls: type, prefix: str, error: ConfigError) -> ConfigError | None:
    # Validation names the section generically ("drive."); report the table actually read.
    section = getattr(cls, "_SECTION", None)
    if section is None or not prefix or prefix == f"{section}.":
        return None
    return ConfigError(str(error).replace(f"{section}.", prefix))


def config_from_mapping(data: Mapping[str, Any]) -> EmulatorConfig:
    """Build an :class:`EmulatorConfig` from nested mappings (a parsed TOML document).

    Missing keys keep their defaults; unknown keys and wrongly typed values raise :class:`ConfigError`.
    """
    return build_dataclass(
        EmulatorConfig, data, "", unknown_key=UNKNOWN_KEY_IN_TABLE, typed=True, reword=_name_the_table
    )


def load_config(path: str | Path) -> EmulatorConfig:
    """Read an emulator configuration from a TOML file (see the module docstring for the layout).

    The tables in :data:`SERVICE_TABLES` are skipped: one file configures the bench and the services.
    """
    data = read_toml(path)
    return config_from_mapping({key: value for key, value in data.items() if key not in SERVICE_TABLES})


def config_with_period(config: EmulatorConfig, period_s: float | None) -> EmulatorConfig:
    """``config`` with Ts replaced by ``period_s`` seconds (a whole number of nanoseconds), if given."""
    if period_s is None:
        return config
    period_ns = round(period_s * 1e9)
    if not (period_s > 0 and abs(period_ns - period_s * 1e9) < 1e-3):
        raise ConfigError(f"ts: must be a positive whole number of nanoseconds in seconds, got {period_s!r}")
    return dataclasses.replace(config, period_ns=period_ns)
