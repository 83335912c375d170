"""Typed parameter values shared by the derivation, the simulator and the daemon.

Defaults are Table 2 of Carrigan, Fidler & Talbot (2019) (see docs/derivation.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from edge.errors import RoughlogError


class ParameterError(RoughlogError, ValueError):
    """A parameter is outside its physical range; the message names it.

    `problems` lists every problem found, one line each (the message alone when
    there is one), so that a configuration reports them all at once."""

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.problems: list[str] = list(problems) if problems else [str(message)]


class SampleRateError(ParameterError):
    """A sample rate below the method's minimum 2 v_max / lambda_min (the message gives the numbers)."""


def min_sample_rate_hz(v_max_mps: float = 20.0, lambda_min_m: float = 0.03) -> float:
    """The sampling rule: the smallest sample rate that resolves lambda_min at v_max, Hz.

    f_s >= 2 v_max / lambda_min (Nyquist on f_max = v_max / lambda_min;
    docs/derivation.md, Carrigan, Fidler & Talbot 2019). 1333.3 Hz for 20 m/s and 30 mm.
    The one rule: `DerivationConfig.min_sample_rate_hz`, the daemon's configuration
    and the timeline all ask this function.
    """
    if not (v_max_mps > 0 and lambda_min_m > 0):
        raise ParameterError(f"v_max_mps and lambda_min_m must be > 0, got {v_max_mps}, {lambda_min_m}")
    return 2.0 * v_max_mps / lambda_min_m


@dataclass(frozen=True)
class VehicleTrack:
    """Vehicle-track parameters (SI units), defaults from the paper's Table 2.

    Attributes:
        bending_stiffness_nm2: rail bending stiffness EI [N m^2].
        rail_mass_kg_per_m: rail mass per unit length m [kg/m].
        foundation_stiffness_n_per_m2: foundation stiffness per unit length k' [N/m^2].
        foundation_damping_ns_per_m2: foundation viscous damping per unit length c' [N s/m^2].
        contact_stiffness_n_per_m: linearised Hertzian contact stiffness k_H [N/m].
        wheel_mass_kg: unsprung mass per wheel m_w [kg].
    """

    bending_stiffness_nm2: float = 6.42e6
    rail_mass_kg_per_m: float = 59.9
    foundation_stiffness_n_per_m2: float = 100e6
    foundation_damping_ns_per_m2: float = 77.46e3
    contact_stiffness_n_per_m: float = 2.7e9
    wheel_mass_kg: float = 1750.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ParameterError(f"vehicle-track parameter {f.name} must be a finite number, got {value!r}")
            if f.name == "foundation_damping_ns_per_m2":
                if value < 0:
                    raise ParameterError(f"vehicle-track parameter {f.name} must be >= 0, got {value!r}")
            elif value <= 0:
                raise ParameterError(f"vehicle-track parameter {f.name} must be > 0, got {value!r}")

    @property
    def damping_ratio(self) -> float:
        """Foundation damping ratio zeta = c' / (2 sqrt(k' m)) (0.5 for Table 2)."""
        return self.foundation_damping_ns_per_m2 / (
            2.0 * math.sqrt(self.foundation_stiffness_n_per_m2 * self.rail_mass_kg_per_m)
        )

    @classmethod
    def from_mapping(cls, values: dict, where: str = "vehicle_track") -> "VehicleTrack":
        """Build from a mapping (e.g. a TOML table); unknown keys are refused by name."""
        known = {f.name for f in fields(cls)}
        for key in values:
            if key not in known:
                raise ParameterError(f"unknown key {where}.{key} (known: {', '.join(sorted(known))})")
        return cls(**values)
