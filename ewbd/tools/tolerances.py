"""Production tolerances of the plant and its sensors, and the samples they give.

One rule: sample i's values come from its own generator, seeded by (seed, i), one uniform
draw per tolerance in the order given, mapped through the distribution's inverse CDF. So a
sample is the same whatever the chunking, the worker or the number of samples around it.

Distributions (``--tolerance KEY=SPEC``, KEY a float key of ``plant:`` or ``sensors:`` as the
config schema names it, or ``rig.disc_speed_radps`` when it is a constant):

- ``±P%`` (or ``+-P%``): uniform within P % of the configured value;
- ``uniform:LOW,HIGH``: uniform on [LOW, HIGH];
- ``normal:SIGMA`` or ``normal:P%`` (mean: the configured value) or ``normal:MEAN,SIGMA``:
  a normal truncated at the schema's bounds for the key (mu > 0, efficiency <= 1, ...); the
  share of the normal cut off is reported.

A uniform range must lie inside the schema's bounds. ``plant.mu_table`` and ``plant.wet_table``
(functions of time), the geometry, the switches and the integer keys are not tolerances; nor is
a key configured null (off: ``plant.mu_fade_temp_c``, ``plant.mu_low_speed_radps``), nor a key of
a plant extension that is off (``EXTENSION_NEEDS``: it would change nothing). The batched engine
is the linear model: a sweep that runs on it alone (``scalar_engine=False``) refuses the
extensions' keys and a config with an extension on.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ewbd.config import EwbdConfig
from ewbd.errors import ConfigError

SECTIONS = ("plant", "sensors", "rig")
NOT_SAMPLED = {"plant.mu_table": "a function of time", "plant.brake_factor_warn_above": "a warning threshold, not a part"}
#: bounds a schema checks in a validator rather than on the field (a constant or a table)
VALIDATOR_BOUNDS = {"rig.disc_speed_radps": [("ge", 0.0)]}
_THERMAL = ("plant.pad_thermal_enabled", lambda p: p.pad_thermal_enabled)
_BY_DIRECTION = ("plant.screw_efficiency_by_direction", lambda p: p.screw_efficiency_by_direction)
#: the float keys that act only through a plant extension: (what turns it on, whether it is on)
EXTENSION_NEEDS = {
    "plant.screw_mean_diameter_m": _BY_DIRECTION, "plant.screw_mode_switch_speed_radps": _BY_DIRECTION,
    **{f"plant.{k}": _THERMAL for k in ("pad_heat_capacity_j_per_k", "pad_thermal_resistance_k_per_w",
                                        "pad_heat_share", "pad_effective_radius_m", "ambient_temp_c",
                                        "mu_ref_temp_c", "mu_temp_coeff_per_k", "mu_fade_temp_c")},
    "plant.mu_fade_coeff_per_k": ("plant.pad_thermal_enabled and plant.mu_fade_temp_c",
                                  lambda p: p.pad_thermal_enabled and p.mu_fade_temp_c is not None),
    "plant.mu_low_speed_radps": ("plant.mu_low_speed_radps", lambda p: p.mu_low_speed_radps is not None),
    "rig.disc_speed_radps": ("plant.pad_thermal_enabled or plant.mu_low_speed_radps",
                             lambda p: p.pad_thermal_enabled or p.mu_low_speed_radps is not None),
}
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_PERCENT = re.compile(rf"(?:±|\+-|\+/-)({_NUMBER})%")


@dataclass(frozen=True)
class Tolerance:
    key: str              # "plant.motor_resistance_ohm"
    spec: str             # as given
    kind: str             # "uniform" or "normal"
    low: float            # uniform: the range; normal: the schema's bounds (may be infinite)
    high: float
    mean: float = math.nan
    sigma: float = math.nan

    @property
    def section(self) -> str:
        return self.key.split(".", 1)[0]

    @property
    def name(self) -> str:
        return self.key.split(".", 1)[1]

    def _cdf_range(self) -> tuple[float, float]:
        from scipy.special import ndtr
        return float(ndtr((self.low - self.mean) / self.sigma)), float(ndtr((self.high - self.mean) / self.sigma))

    @property
    def truncated_share(self) -> float:
        """The share of the normal outside the schema's bounds (0 for a uniform)."""
        if self.kind != "normal":
            return 0.0
        a, b = self._cdf_range()
        return 1.0 - (b - a)

    def values(self, u: np.ndarray) -> np.ndarray:
        """The inverse CDF at uniforms ``u`` in [0, 1)."""
        if self.kind == "uniform":
            return self.low + (self.high - self.low) * u
        from scipy.special import ndtri
        a, b = self._cdf_range()
        x = self.mean + self.sigma * ndtri(a + (b - a) * u)
        return np.clip(x, self.low, self.high)  # ndtri's rounding at the very edge: stay inside

    def describe(self) -> str:
        if self.kind == "uniform":
            return f"uniform [{self.low:.6g}, {self.high:.6g}]"
        cut = self.truncated_share
        return (f"normal mean {self.mean:.6g} sigma {self.sigma:.6g}"
                + (f", truncated to [{self.low:.6g}, {self.high:.6g}]: {cut * 100:.3g} % cut off" if cut > 0 else ""))


def parse_tolerance(arg: str, config: EwbdConfig) -> Tolerance:
    """``KEY=SPEC`` -> Tolerance (``ConfigError`` naming the key or the spec)."""
    key, sep, spec = arg.partition("=")
    key, spec = key.strip(), spec.strip()
    if not sep or not key or not spec:
        raise ConfigError(f"--tolerance {arg!r}: expected KEY=SPEC, e.g. plant.motor_resistance_ohm=±10%")
    nominal, lo, hi = _key_bounds(key, config)
    m = _PERCENT.fullmatch(spec)
    if m:
        p = float(m.group(1)) / 100.0
        tol = Tolerance(key, spec, "uniform", nominal * (1 - p), nominal * (1 + p))
        tol = Tolerance(key, spec, "uniform", min(tol.low, tol.high), max(tol.low, tol.high))
    elif spec.startswith("uniform:"):
        a, b = _numbers(arg, spec[len("uniform:"):], 2)
        if not a < b:
            raise ConfigError(f"--tolerance {arg!r}: uniform:LOW,HIGH needs LOW < HIGH")
        tol = Tolerance(key, spec, "uniform", a, b)
    elif spec.startswith("normal:"):
        body = spec[len("normal:"):]
        if body.endswith("%"):
            mean, sigma = nominal, abs(nominal) * _numbers(arg, body[:-1], 1)[0] / 100.0
        else:
            nums = _numbers(arg, body, None)
            mean, sigma = (nominal, nums[0]) if len(nums) == 1 else nums
        if not sigma > 0 or not lo <= mean <= hi:
            raise ConfigError(f"--tolerance {arg!r}: normal needs sigma > 0 and its mean within {key}'s bounds")
        return Tolerance(key, spec, "normal", lo, hi, mean, sigma)
    else:
        raise ConfigError(f"--tolerance {arg!r}: expected ±P%, uniform:LOW,HIGH, normal:SIGMA, normal:P% "
                          "or normal:MEAN,SIGMA")
    if tol.low < lo or tol.high > hi or (tol.low == lo and lo in _open_bounds(key)) \
            or (tol.high == hi and hi in _open_bounds(key)):
        raise ConfigError(f"--tolerance {arg!r}: [{tol.low:g}, {tol.high:g}] leaves {key}'s bounds "
                          f"{_bounds_text(key)}")
    return tol


def sweep_tolerances(flag: str, samples: int, specs: list[str], config: EwbdConfig,
                     fixed_scenarios: bool, *, scalar_engine: bool = False) -> list[Tolerance]:
    """The checked tolerances of a sweep's command line (``flag``: ``--monte-carlo`` or
    ``--robust-monte-carlo``), before anything runs; ``fixed_scenarios``: --mu/--geometry were given too;
    ``scalar_engine``: the sweep runs a sample on the scalar engine when a plant extension is on
    (else the extensions and their keys are refused: the batched engine is the linear model)."""
    if samples < 1:
        raise ConfigError(f"{flag} {samples}: needs at least 1 sample")
    if fixed_scenarios:
        raise ConfigError(f"{flag} samples the config's plant: give plant.mu as a --tolerance, "
                          "plant.geometry with --set (not --mu/--geometry)")
    if not specs:
        raise ConfigError(f"{flag}: give at least one --tolerance KEY=SPEC")
    if config.plant.mu_table is not None:
        raise ConfigError(f"{flag}: plant.mu_table is set; the sweep samples plant.mu (unset the table)")
    on = config.plant.extensions_on
    if on and not scalar_engine:
        raise ConfigError(f"{flag}: plant.{on[0]} is on, and this sweep runs on the batched engine, the linear "
                          "model (it has no plant extensions): turn it off, or sweep with `ewbd robustness "
                          "--monte-carlo`")
    if not scalar_engine:
        ext = [k for k in (a.partition("=")[0].strip() for a in specs) if k in EXTENSION_NEEDS]
        if ext:
            raise ConfigError(f"{flag}: --tolerance {ext[0]} is a plant extension's key, and this sweep runs on "
                              "the batched engine, the linear model: sweep it with `ewbd robustness --monte-carlo`")
    tolerances = [parse_tolerance(a, config) for a in specs]
    keys = [t.key for t in tolerances]
    twice = sorted(k for k in keys if keys.count(k) > 1)
    if twice:
        raise ConfigError(f"--tolerance: {twice[0]} given twice")
    return tolerances


def _numbers(arg: str, body: str, count: int | None) -> list[float]:
    parts = [p.strip() for p in body.split(",")]
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"--tolerance {arg!r}: {body!r} is not a list of numbers") from None
    if (count is not None and len(nums) != count) or (count is None and len(nums) not in (1, 2)) \
            or not all(math.isfinite(x) for x in nums):
        raise ConfigError(f"--tolerance {arg!r}: wrong count of finite numbers in {body!r}")
    return nums


def _field(key: str):
    from typing import get_args

    from sim_backend.params import PlantParams, RigParams, SensorParams
    section, _, name = key.partition(".")
    models = {"plant": PlantParams, "sensors": SensorParams, "rig": RigParams}
    if section not in models or name not in models[section].model_fields:
        raise ConfigError(f"--tolerance {key}: unknown key (a float key of {', '.join(SECTIONS)}, "
                          "as in the config schema)")
    if key in NOT_SAMPLED:
        raise ConfigError(f"--tolerance {key}: not sampled ({NOT_SAMPLED[key]})")
    f = models[section].model_fields[name]
    # float, or a float that may also be null (off) or a table (rig.disc_speed_radps): the configured
    # value decides (_key_bounds)
    if f.annotation is not float and float not in get_args(f.annotation):
        raise ConfigError(f"--tolerance {key}: not a float key (geometry, switches, tables and integers are "
                          "not tolerances)")
    return f


def _limits(key: str) -> list[tuple[str, float]]:
    return [(op, getattr(c, op)) for c in _field(key).metadata for op in ("gt", "ge", "lt", "le")
            if hasattr(c, op)] + VALIDATOR_BOUNDS.get(key, [])


def _open_bounds(key: str) -> set[float]:
    return {v for op, v in _limits(key) if op in ("gt", "lt")}


def _bounds_text(key: str) -> str:
    sym = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    lim = _limits(key)
    return " and ".join(f"{sym[op]} {v:g}" for op, v in lim) if lim else "(none)"


def _key_bounds(key: str, config: EwbdConfig) -> tuple[float, float, float]:
    """(configured value, lower bound, upper bound) of a tolerance key."""
    _field(key)
    section, _, name = key.partition(".")
    nominal = getattr(getattr(config, section), name)
    if nominal is None:
        raise ConfigError(f"--tolerance {key}: configured null (off); set a value with --set {key}=... first")
    if isinstance(nominal, list):
        raise ConfigError(f"--tolerance {key}: configured as a table over time; a tolerance needs a constant")
    if key in EXTENSION_NEEDS:
        switch, is_on = EXTENSION_NEEDS[key]
        if not is_on(config.plant):
            raise ConfigError(f"--tolerance {key}: its plant extension is off ({switch}): it would change "
                              "nothing; turn it on with --set")
    lo, hi = -math.inf, math.inf
    for op, v in _limits(key):
        if op in ("gt", "ge"):
            lo = max(lo, v)
        else:
            hi = min(hi, v)
    return float(nominal), lo, hi


def draw(tolerances: list[Tolerance], seed: int, start: int, stop: int) -> dict[str, np.ndarray]:
    """The values of samples start..stop-1, by key: each sample from its own (seed, index) stream."""
    u = np.array([np.random.default_rng([seed, i]).random(len(tolerances)) for i in range(start, stop)])
    u = u.reshape(stop - start, len(tolerances))
    return {t.key: t.values(u[:, j]) for j, t in enumerate(tolerances)}


def plant_samples(config: EwbdConfig, tolerances: list[Tolerance], n: int,
                  seed: int) -> tuple[list[tuple[float, tuple[tuple[str, float], ...]]], int]:
    """Samples 0..n-1 as (mu, the other keys' values) without those whose wedge self-locks
    (mu >= tan alpha), and how many those were."""
    values = draw(tolerances, seed, 0, n)
    out, locked = [], 0
    for i in range(n):
        mu = float(values["plant.mu"][i]) if "plant.mu" in values else config.plant.mu
        extra = tuple((k, float(v[i])) for k, v in values.items() if k != "plant.mu")
        if mu >= math.tan(math.radians(dict(extra).get("plant.alpha_deg", config.plant.alpha_deg))):
            locked += 1
        else:
            out.append((mu, extra))
    return out, locked
