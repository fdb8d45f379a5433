"""A plan's cases expanded into case runs: case settings over the defaults, matrix points,
repetitions; each one's config and profile built as `ewbd run` builds them.

The rule: expansion is where a plan meets ewbd's own validation (ewbd/config.py's ``load_config``
with the case's ``--set`` list, ewbd/programmes.py's ``parse_programme``, the service's force
bounds): a case that expands runs; one that does not is one ``ConfigError`` naming the case.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import re
from pathlib import Path
from typing import Any

from ewbd.campaign.plan import PLANT_SECTIONS, Case, CaseSettings, Limits, Plan
from ewbd.config import EwbdConfig, load_config, parse_yaml
from ewbd.errors import ConfigError, EwbdError
from ewbd.profiles import Profile, check_profile_forces
from ewbd.programmes import checked_ticks, parse_programme

@dataclasses.dataclass(frozen=True)
class CaseRun:
    """One case and repetition, resolved: what to run, against which limits."""

    key: str                      # id, the matrix point and the repetition: unique in the campaign
    case_id: str
    rep: int
    reps: int
    where: str                    # the plan key it came from, for messages (cases[2])
    profile_spec: str             # as given to `ewbd run --profile` (a file: absolute)
    profile: Profile
    config_file: str | None       # absolute
    overrides: tuple[str, ...]    # --set KEY=VALUE, in order: gains file, set, matrix, rate
    config: EwbdConfig
    raw_config: dict
    backend: str | None           # None: the service's own (--socket)
    rate_hz: float
    timeout_s: float
    limits: Limits
    changed_keys: tuple[str, ...]  # dotted keys the case changes (gains, set, matrix, rate)

    @property
    def slug(self) -> str:
        """The case's directory name under cases/."""
        return re.sub(r"[^A-Za-z0-9._=-]+", "_", self.key).strip("_")


def merge_limits(base: Limits, over: Limits | None) -> Limits:
    """``over``'s limits over ``base``'s, per direction and field: a field the case gives (also as
    null: no limit) replaces the default's."""
    if over is None:
        return base
    out = {}
    for direction in Limits.model_fields:
        b, o = getattr(base, direction), getattr(over, direction)
        if o is None or b is None or direction not in over.model_fields_set:
            out[direction] = o if direction in over.model_fields_set else b
            continue
        fields = {name: getattr(o if name in o.model_fields_set else b, name) for name in type(b).model_fields}
        out[direction] = type(b)(**fields)
    return Limits(**out)


def _assignment(key: str, value: Any) -> str:
    """KEY=VALUE as `ewbd run --set` takes it (the value in JSON, which is YAML)."""
    return f"{key}={json.dumps(value)}"


def _resolve(path: str, plan_dir: Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() else plan_dir / p


def gains_assignments(path: Path, where: str) -> list[tuple[str, Any]]:
    """A gains file's ``controller:`` section as dotted keys (checked by the config schema later)."""
    try:
        data = parse_yaml(path.read_text(), str(path))
    except OSError as exc:
        raise ConfigError(f"{where}.gains: {path}: cannot read ({exc.strerror or exc})") from None
    section = data.get("controller") if isinstance(data, dict) else None
    if not isinstance(section, dict) or not section or set(data) != {"controller"}:
        raise ConfigError(f"{where}.gains: {path}: expected a file with a controller: section only "
                          "(e.g. what `ewbd tune --write` writes)")
    return [(f"controller.{k}", v) for k, v in section.items()]


def _profile_spec(spec: str, plan_dir: Path) -> str:
    if spec in ("programme",) or spec.startswith(("step:", "ident-")):
        return spec
    return str(_resolve(spec, plan_dir))


def _case_settings(plan: Plan, case: Case) -> CaseSettings:
    """The case's settings over the plan's defaults: a key the case gives wins; ``set:`` and
    ``limits:`` are merged key by key."""
    d = plan.defaults
    out = {name: getattr(case if name in case.model_fields_set else d, name) for name in CaseSettings.model_fields}
    out["set"] = {**(d.set or {}), **(case.set or {})}
    out["limits"] = merge_limits(d.limits or Limits(), case.limits)
    return CaseSettings.model_construct(**out)


def _matrix_points(case: Case) -> list[list[tuple[str, Any]]]:
    keys = list((case.matrix or {}).keys())
    return [list(zip(keys, values)) for values in itertools.product(*(case.matrix or {}).values())] or [[]]


def _point_name(point: list[tuple[str, Any]]) -> str:
    return ",".join(f"{k.rsplit('.', 1)[-1] if k.count('.') else k}={v:g}" if isinstance(v, (int, float))
                    and not isinstance(v, bool) else f"{k.rsplit('.', 1)[-1]}={v}" for k, v in point)


def expand(plan: Plan, plan_dir: Path, backend: str | None, fast: bool, base_config: str | None = None) -> list[CaseRun]:
    """Every case and repetition of the plan, each validated as `ewbd run` would validate it.
    ``backend``: the campaign's (--backend; None: the service's, --socket); a case may name its own.
    ``base_config``: the config file of a case without ``config:`` (--socket: the service's)."""
    out: list[CaseRun] = []
    for i, case in enumerate(plan.cases):
        where = f"cases[{i}]"
        s = _case_settings(plan, case)
        if s.profile is None:
            raise ConfigError(f"plan: {where}.profile: missing (in the case or in defaults)")
        for point in _matrix_points(case):
            name = case.id + (f"[{_point_name(point)}]" if point else "")
            out += _expand_one(plan, plan_dir, s, case, point, name, where, backend, fast, base_config)
    keys = [c.key for c in out]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ConfigError(f"plan: cases expand to the same name twice: {dup[0]} (give the cases distinct ids)")
    return out


def _expand_one(plan: Plan, plan_dir: Path, s: CaseSettings, case: Case, point: list[tuple[str, Any]], name: str,
                where: str, backend: str | None, fast: bool, base_config: str | None) -> list[CaseRun]:
    """The repetitions of one matrix point of a case (they share their config)."""
    case_backend = s.backend or backend
    if fast and case_backend != "sim":
        raise ConfigError(f"plan: {where}.backend: {case_backend}: --fast runs the model only (sim)")
    assignments: list[tuple[str, Any]] = []
    if s.gains is not None:
        assignments += gains_assignments(_resolve(s.gains, plan_dir), where)
    assignments += list((s.set or {}).items()) + point
    if s.rate_hz is not None:
        assignments.append(("loop.rate_hz", float(s.rate_hz)))
    config_file = str(_resolve(s.config, plan_dir)) if s.config is not None else base_config
    overrides = tuple(_assignment(k, v) for k, v in assignments)
    try:
        config, raw = load_config(config_file, list(overrides))
        profile = parse_programme(_profile_spec(s.profile, plan_dir))
        check_profile_forces(profile, config.service)
        checked_ticks(profile.duration_s, config.loop.rate_hz, f"profile {profile.name}")
    except EwbdError as exc:
        raise ConfigError(f"plan: {where} ({name}): {exc}") from None
    plant_keys = [k for k, _ in assignments if k.split(".")[0] in PLANT_SECTIONS]
    if case_backend == "socketcan" and plant_keys:
        raise ConfigError(f"plan: {where} ({name}): {plant_keys[0]}: a plant key on socketcan, where the plant "
                          "is the rig (plant keys are for --backend sim or vcan)")
    timeout = float(s.timeout_s) if s.timeout_s is not None else profile.duration_s + float(plan.timeout_margin_s)
    reps = s.repeat or 1
    return [CaseRun(key=name + (f"#{r}" if reps > 1 else ""), case_id=case.id, rep=r, reps=reps, where=where,
                    profile_spec=_profile_spec(s.profile, plan_dir), profile=profile, config_file=config_file,
                    overrides=overrides, config=config, raw_config=raw, backend=case_backend,
                    rate_hz=config.loop.rate_hz, timeout_s=timeout, limits=s.limits or Limits(),
                    changed_keys=tuple(dict.fromkeys(k for k, _ in assignments)))
            for r in range(1, reps + 1)]


def profile_steps(profile: Profile) -> list[float]:
    """The times of the profile's jumps (a repeated time with a new force), for the progress line."""
    t, v = profile.times_s, profile.values_n
    return [t[i] for i in range(1, len(t)) if t[i] == t[i - 1] and v[i] != v[i - 1]]
