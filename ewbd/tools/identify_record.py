"""The experiment log as `ewbd identify` fits it: the armed open-loop stretch of an ``ident-*``
experiment on the grid of the plant's own periods.

One rule: a Record holds, per period, the voltage the driver held over it and the measurement that
closed it (NaN where none did), reconstructed from the log's send and sample times as the driver
stepped; anything that cannot support a fit (missing channels, closed loop, too short, no
excitation, the wrong contact for the model) is one IdentifyError naming it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ewbd.errors import EwbdError

MIN_SAMPLES = 200
MIN_ACTIVE_S = 1.0
MIN_VOLTAGE_STD_V = 0.05


class IdentifyError(EwbdError):
    """The log cannot support the identification (missing channels, too short, no excitation...)."""

    exit_code = 2


@dataclass


class Record:
    """The experiment on the uniform tick grid: u held per tick, measurements where a tick ran."""

    dt_s: float
    t_s: np.ndarray
    u_v: np.ndarray
    i_a: np.ndarray        # NaN where the tick was skipped
    theta_rad: np.ndarray
    force_n: np.ndarray
    profile: str
    backend: str


class Channels(Protocol):
    """What a model kind (ewbd.tools.identify_motor.MotorModel) asks of the log."""

    telemetry: tuple[str, ...]  # the /ewb/telemetry fields it fits
    needs: str                  # those, in words, for the missing-channels message

    def check_contact(self, path: str, max_force_n: float) -> None:
        """IdentifyError unless the load cell's peak says the pad was where the model needs it."""


def _meta_config(log) -> dict:
    import yaml
    text = log.metadata.get("config", {}).get("yaml")
    try:
        return yaml.safe_load(text) if text else {}
    except yaml.YAMLError:
        return {}


def read_record(log, path: str, kind: Channels) -> Record:
    """The armed experiment of ``log`` as a Record for ``kind``, or IdentifyError naming what is missing."""
    need = {"/ewb/control": ["voltage_cmd_v", "loop_state"], "/ewb/telemetry": list(kind.telemetry),
            "/ewb/loop": ["tick"]}
    missing = [f"{t}.{f}" for t, fs in need.items() for f in fs
               if t not in log.topics or f not in log.topics[t].fields]
    if missing:
        raise IdentifyError(f"log {path}: missing channels {', '.join(missing)} (identify needs {kind.needs})")
    ctl, tel, lp = log["/ewb/control"], log["/ewb/telemetry"], log["/ewb/loop"]
    n = min(len(ctl), len(tel), len(lp))
    meta = log.metadata.get("config", {})
    profile, backend = meta.get("profile", "?"), meta.get("backend", "?")
    cfg = _meta_config(log)
    rate = float(cfg.get("loop", {}).get("rate_hz", 0) or 0)
    armed = np.asarray(ctl["loop_state"][:n]) == 1
    if "output_enabled" in ctl.fields:
        armed &= np.asarray(ctl["output_enabled"][:n], dtype=bool)
    terms = sum(np.abs(np.asarray(ctl[f][:n], dtype=float)) for f in ("p_term_v", "i_term_v", "d_term_v")
                if f in ctl.fields)
    if not profile.startswith("ident-") or (np.ndim(terms) and np.nanmax(np.where(armed, terms, 0.0)) > 0):
        raise IdentifyError(f"log {path}: recorded in closed loop (profile {profile}); identify needs an open-loop "
                            "experiment (ewbd run --profile ident-prbs|ident-steps|ident-ramp)")
    idx = np.flatnonzero(armed)
    if len(idx) == 0:
        raise IdentifyError(f"log {path}: the loop never armed: no experiment in it")
    # the first contiguous armed stretch (a fault ends it)
    breaks = np.flatnonzero(np.diff(idx) != 1)
    idx = idx[: breaks[0] + 1] if len(breaks) else idx
    if rate <= 0:
        raise IdentifyError(f"log {path}: no loop.rate_hz in the config metadata")
    dt = 1.0 / rate
    rec = _on_the_plant_grid(log, n, idx, dt, profile, backend)
    m = len(rec.u_v)
    n_samples = int(np.sum(~np.isnan(rec.theta_rad)))
    if n_samples < MIN_SAMPLES or m * dt < MIN_ACTIVE_S:
        raise IdentifyError(f"log {path}: too short: {n_samples} armed samples over {m * dt:.2f} s "
                            f"(need >= {MIN_SAMPLES} samples and >= {MIN_ACTIVE_S:g} s of experiment)")
    u = rec.u_v
    if np.std(u) < MIN_VOLTAGE_STD_V:
        raise IdentifyError(f"log {path}: no excitation: the voltage is constant at {np.mean(u):.3g} V "
                            f"(std {np.std(u):.2g} V < {MIN_VOLTAGE_STD_V:g} V)")
    for name, arr in (("current_a", rec.i_a), ("encoder_angle_rad", rec.theta_rad)):
        if np.all(np.isnan(arr)) or np.nanstd(arr) == 0:
            raise IdentifyError(f"log {path}: /ewb/telemetry.{name} never changes: no response to identify from")
    kind.check_contact(path, np.nanmax(np.abs(rec.force_n)) if not np.all(np.isnan(rec.force_n)) else 0.0)
    return rec


def _on_the_plant_grid(log, n: int, idx: np.ndarray, dt: float, profile: str, backend: str) -> Record:
    """The armed stretch on the grid of the plant's own periods, as the driver stepped it.

    Each distinct telemetry sample (its own time: the model's step, or the frame's kernel
    timestamp on a bus) is one step of the driver, which applies the newest command it has
    received for every period since its previous step (a firmware that missed periods catches
    up with the command it has then, as the firmware-sim and a real watchdogged driver do).
    So: period index of a sample K = floor((t - phase)/dt) with the phase of the on-time samples;
    the periods since the previous sample get the newest command sent before the sample
    (send time = tick deadline + lateness + compute in real time, the deadline on a simulated
    clock); the sample is the state after them. On
    the model backend this is exactly one period per tick with the previous tick's command.
    """
    tel = log["/ewb/telemetry"]
    # the distinct samples of the armed stretch (a tick without a new frame repeats the old one)
    t_s_all = np.asarray(tel.publish_time[:n], dtype=np.int64)
    sel = np.arange(idx[0], idx[-1] + 1)
    t_smp, first = np.unique(t_s_all[sel], return_index=True)
    rows = sel[first]
    counter = (np.asarray(tel["telemetry_alive_counter"][:n], dtype=np.int64)[rows]
               if "telemetry_alive_counter" in tel.fields else np.full(len(rows), -1))
    grid = _driver_steps(t_smp, counter, dt)
    u = _held_commands(grid, t_smp, _CommandsSent.of(log, n), dt)
    rows, k_idx = rows[grid.keep], grid.k_idx[grid.keep]
    m = len(u)

    def col(f: str) -> np.ndarray:
        out = np.full(m, np.nan)
        if f in tel.fields:
            out[k_idx] = np.asarray(tel[f][:n], dtype=float)[rows]
        return out
    return Record(dt, np.arange(m) * dt, u, col("current_a"), col("encoder_angle_rad"), col("force_n"),
                  profile, backend)


@dataclass(frozen=True)


class _CommandsSent:
    """The voltage commands of the log (0 V where the output was off) in the order they left the PC."""

    send_ns: np.ndarray
    volts: np.ndarray

    @classmethod
    def of(cls, log, n: int) -> _CommandsSent:
        ctl, lp = log["/ewb/control"], log["/ewb/loop"]
        t_cmd = np.asarray(ctl.log_time[:n], dtype=np.int64)
        late = np.nan_to_num(np.asarray(lp["lateness_us"][:n], dtype=float)) if "lateness_us" in lp.fields else 0.0
        comp = np.nan_to_num(np.asarray(lp["compute_us"][:n], dtype=float)) if "compute_us" in lp.fields else 0.0
        if log.metadata.get("config", {}).get("fast") == "True":
            send_ns = t_cmd + 1  # a simulated clock: the command leaves at its deadline (compute is wall time)
        else:
            send_ns = t_cmd + np.round((late + comp) * 1e3).astype(np.int64)
        volts = np.asarray(ctl["voltage_cmd_v"][:n], dtype=float)
        if "output_enabled" in ctl.fields:
            volts = np.where(np.asarray(ctl["output_enabled"][:n], dtype=bool), volts, 0.0)
        order = np.argsort(send_ns, kind="stable")
        return cls(send_ns[order], volts[order])

    def at(self, t_ns) -> np.ndarray:
        """The newest command sent before ``t_ns``."""
        i = np.searchsorted(self.send_ns, t_ns, side="left") - 1
        return np.where(i >= 0, self.volts[np.clip(i, 0, None)], 0.0)


@dataclass(frozen=True)


class _DriverSteps:
    """Which period each telemetry sample closes: ``d`` the deadline index of each sample, ``keep``
    the samples that are a new step, ``gap`` the frames between steps (0: no bus counter), and the
    phase of the deadline grid (``edge``) and the typical lateness of an on-time step (``lat``),
    both in periods."""

    d: np.ndarray
    keep: np.ndarray
    gap: np.ndarray
    edge: float
    lat: float

    @property
    def k_idx(self) -> np.ndarray:
        return self.d - self.d[0]


def _driver_steps(t_smp: np.ndarray, counter: np.ndarray, dt: float) -> _DriverSteps:
    """The deadline grid of the driver: its on-time steps are the early edge of the sample times' phase."""
    t_rel = (t_smp - t_smp[0]) * 1e-9 / dt
    wrapped = (t_rel + 0.5) % 1.0 - 0.5
    edge = float(np.percentile(wrapped, 1))
    lat = float(np.median(wrapped)) - edge          # typical lateness of an on-time step (periods)
    d_t = np.floor(t_rel - edge + 1e-3).astype(np.int64)  # the latest deadline at or before each sample
    d = np.empty(len(t_smp), np.int64)
    d[0] = d_t[0]
    keep = np.ones(len(t_smp), bool)
    gap = np.zeros(len(t_smp), np.int64)
    for j in range(1, len(t_smp)):
        prev = d[j - 1]
        if counter[j] >= 0 and counter[j - 1] >= 0:
            g = int((counter[j] - counter[j - 1]) % 16)
            if g == 0:                       # the same frame again
                keep[j], d[j] = False, prev
                continue
            # consecutive steps: a step serves the deadline after the previous step ended (a late
            # wake-up is caught up at the next step); frames the PC did not keep: on-time steps
            want = d_t[j - 1] + 1 if g == 1 else d_t[j]
            d[j] = min(max(want, prev + g), max(d_t[j], prev + 1))
            gap[j] = g
        else:                                # no bus (the model backend): one step per sample time
            d[j] = max(d_t[j], prev + 1)
            gap[j] = 0
        if d[j] <= prev:
            keep[j], d[j] = False, prev
    return _DriverSteps(d, keep, gap, edge, lat)


def _held_commands(grid: _DriverSteps, t_smp: np.ndarray, sent: _CommandsSent, dt: float) -> np.ndarray:
    """The voltage held over each period of the grid, up to the last kept sample."""
    kk, tt, gg = grid.k_idx[grid.keep], t_smp[grid.keep], grid.gap[grid.keep]
    u = np.zeros(int(kk[-1]) + 1)
    for a, b, t_j, g in zip(kk[:-1], kk[1:], tt[1:], gg[1:]):
        if g == 1:   # one step of the driver (catching up if it was late): the command it had then
            u[a:b] = sent.at(np.array([t_j]))[0]
        else:        # steps on time at their deadlines (+ the typical lateness), the last one at t_j
            q = np.arange(a + 1, b + 1)
            when = t_smp[0] + np.round((q + grid.d[0] + grid.edge + grid.lat) * dt * 1e9).astype(np.int64)
            u[a:b] = sent.at(np.minimum(when, t_j))
    return u
