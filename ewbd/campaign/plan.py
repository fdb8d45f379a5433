"""The campaign plan: its YAML schema (pydantic, strict) and its parsing.

The rule: a plan is refused whole before anything runs; every problem is one ``ConfigError``
line naming the key (``cases[2].limits.apply.overshoot_pct.maximum: ...``, an unknown key with
the keys allowed there). Limits use the step metrics' own field names (``ewbd.metrics.StepMetrics``)
and OpenHTF's ``in_range`` bounds with marginal bands. Its cases become case runs in expand.py.
"""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator

from ewbd.config import parse_yaml
from ewbd.errors import ConfigError
from ewbd.metrics import StepMetrics

_STRICT = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)

#: a case runs its profile this much longer than the profile at most, by default (start-up,
#: the backend's opening, the log's close); ``timeout_margin_s`` in the plan changes it
DEFAULT_TIMEOUT_MARGIN_S = 30.0
#: StepMetrics fields that say which step it is, not how it went (never limited)
STEP_IDENTITY = ("direction", "t_step_s", "from_n", "to_n", "hold_s")
STEP_FIELDS = tuple(f.name for f in dataclasses.fields(StepMetrics) if f.name not in STEP_IDENTITY)
#: what a run is judged on besides its steps (ewbd run's summary; the service's status and log)
RUN_FIELDS = ("faults", "overruns", "lateness_us_p99", "dropped_ticks")
BACKENDS = ("sim", "vcan", "socketcan")
#: config sections that describe the model plant (refused on socketcan, where the plant is the rig)
PLANT_SECTIONS = ("plant", "sensors")


class Limit(BaseModel):
    """OpenHTF's ``in_range(minimum, maximum, marginal_minimum, marginal_maximum)``: outside
    [minimum, maximum] FAIL; inside it but outside [marginal_minimum, marginal_maximum] MARGINAL
    (a pass close to the limit); else PASS. Any bound may be left out."""

    model_config = _STRICT
    minimum: float | None = None
    maximum: float | None = None
    marginal_minimum: float | None = None
    marginal_maximum: float | None = None

    @model_validator(mode="before")
    @classmethod
    def _ints_are_numbers(cls, data: Any) -> Any:
        # strict mode refuses an int where a float is declared; a YAML "5" is a number all the same
        if isinstance(data, dict):
            return {k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v for k, v in data.items()}
        return data

    @model_validator(mode="after")
    def _ordered(self) -> "Limit":
        if all(v is None for v in (self.minimum, self.maximum)):
            raise ValueError("give minimum and/or maximum (the marginal bounds lie within them)")
        if self.marginal_minimum is not None and self.minimum is None:
            raise ValueError("marginal_minimum needs minimum")
        if self.marginal_maximum is not None and self.maximum is None:
            raise ValueError("marginal_maximum needs maximum")
        chain = [v for v in (self.minimum, self.marginal_minimum, self.marginal_maximum, self.maximum) if v is not None]
        if chain != sorted(chain):
            raise ValueError("needs minimum <= marginal_minimum <= marginal_maximum <= maximum")
        return self


def _step_limit_type(name: str) -> Any:
    kind = StepMetrics.__dataclass_fields__[name].type
    return (bool | None) if "bool" in str(kind) else (Limit | None)


#: limits on each step of one direction: the StepMetrics fields (a bool field takes the expected value)
StepLimits = create_model("StepLimits", __config__=_STRICT,
                          **{name: (_step_limit_type(name), None) for name in STEP_FIELDS})
RunLimits = create_model("RunLimits", __config__=_STRICT, **{name: (Limit | None, None) for name in RUN_FIELDS})


class Limits(BaseModel):
    model_config = _STRICT
    apply: StepLimits | None = None      # type: ignore[valid-type]
    release: StepLimits | None = None    # type: ignore[valid-type]
    run: RunLimits | None = None         # type: ignore[valid-type]


class Tolerance(BaseModel):
    """A measurement equals its baseline within ``abs`` (its unit) or ``pct`` (of the baseline)."""

    model_config = _STRICT
    abs: float | None = Field(default=None, ge=0)
    pct: float | None = Field(default=None, ge=0)

    @model_validator(mode="before")
    @classmethod
    def _ints_are_numbers(cls, data: Any) -> Any:
        return Limit._ints_are_numbers(data)

    @model_validator(mode="after")
    def _one(self) -> "Tolerance":
        if self.abs is None and self.pct is None:
            raise ValueError("give abs and/or pct")
        return self


class Regression(BaseModel):
    model_config = _STRICT
    default: Tolerance = Tolerance(pct=5.0)
    tolerances: dict[str, Tolerance] = {}

    @model_validator(mode="after")
    def _known(self) -> "Regression":
        for key in self.tolerances:
            if key not in STEP_FIELDS + RUN_FIELDS:
                raise ValueError(f"tolerances: unknown measurement {key!r} (known: {', '.join(STEP_FIELDS + RUN_FIELDS)})")
        return self


class Metadata(BaseModel):
    model_config = _STRICT
    rig: str | None = None
    operator: str | None = None
    dut: str | None = None
    pad: str | None = None
    notes: str | None = None


class CaseSettings(BaseModel):
    """What a case is made of; ``defaults:`` gives it for every case, a case overrides it."""

    model_config = _STRICT
    profile: str | None = None
    config: str | None = None   # a config file (as `ewbd run --config`), relative to the plan
    gains: str | None = None    # a file with a controller: section (ewbd tune --write), relative to the plan
    set: dict[str, Any] | None = None   # dotted config keys, as --set KEY=VALUE
    repeat: int | None = Field(default=None, ge=1, le=1000)
    backend: Literal["sim", "vcan", "socketcan"] | None = None
    rate_hz: float | int | None = Field(default=None, gt=0)
    timeout_s: float | int | None = Field(default=None, gt=0)
    limits: Limits | None = None


class Case(CaseSettings):
    id: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")
    matrix: dict[str, list[Any]] | None = None  # dotted key -> values: one case per combination

    @model_validator(mode="after")
    def _matrix(self) -> "Case":
        for key, values in (self.matrix or {}).items():
            if not values:
                raise ValueError(f"matrix: {key}: needs at least one value")
        return self


class Plan(BaseModel):
    model_config = _STRICT
    campaign: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")
    description: str | None = None
    metadata: Metadata = Metadata()
    on_fault: Literal["stop", "continue"] = "stop"
    timeout_margin_s: float | int = Field(default=DEFAULT_TIMEOUT_MARGIN_S, gt=0)
    defaults: CaseSettings = CaseSettings()
    regression: Regression = Regression()
    cases: list[Case] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique_ids(self) -> "Plan":
        seen = set()
        for c in self.cases:
            if c.id in seen:
                raise ValueError(f"cases: id {c.id!r} given twice")
            seen.add(c.id)
        return self


def _where(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _describe(err: dict) -> str:
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith(("function-", "union["))))
    # pydantic names the branch of an optional field (".Limit", ".bool"): not a key of the plan
    loc = tuple(p for p in loc if p not in ("Limit", "StepLimits", "RunLimits", "bool", "float", "int", "str"))
    where = _where(loc) or "(top)"
    if err["type"] == "extra_forbidden":
        return f"{where}: unknown key"
    if err["type"] == "missing":
        return f"{where}: missing"
    msg = re.sub(r"^Value error, ", "", err["msg"])
    if err["type"].startswith("value_error"):
        return f"{where}: {msg}"
    return f"{where}: {msg} (got {err.get('input')!r})"


def _allowed(err: dict, model: type[BaseModel]) -> str:
    """For an unknown key: the keys allowed where it is."""
    node: Any = model
    for part in err["loc"][:-1]:
        if isinstance(part, int) or node is None:
            continue
        field = getattr(node, "model_fields", {}).get(part)
        if field is None:
            node = None
            break
        ann = field.annotation
        args = [a for a in getattr(ann, "__args__", ()) if isinstance(a, type) and issubclass(a, BaseModel)]
        node = args[0] if args else (ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None)
        if node is None and "list[" in str(ann):
            node = Case
    return f" (allowed: {', '.join(node.model_fields)})" if node is not None and hasattr(node, "model_fields") else ""


def parse_plan(data: Any, source: str) -> Plan:
    """The plan from its YAML data, or one ConfigError naming the key."""
    if not isinstance(data, dict):
        raise ConfigError(f"plan {source}: expected a mapping (campaign, cases, ...)")
    try:
        return Plan.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        extra = _allowed(err, Plan) if err["type"] == "extra_forbidden" else ""
        raise ConfigError(f"plan {source}: {_describe(err)}{extra}") from None


def read_plan(path: str | Path) -> tuple[Plan, dict]:
    """The plan file, validated: (Plan, its raw data, kept verbatim in the record)."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"plan {path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    data = parse_yaml(text, f"plan {path}")
    return parse_plan(data, str(path)), data
