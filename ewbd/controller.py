"""Discrete parallel PID with a first-order filtered derivative.

    u = Kp (b r - y) + Ki ∫e + Kd s/(Tf s + 1) (c r - y),  e = r - y,  then limits

The integral and the derivative filter are each discretized by a selectable method
(forward Euler, backward Euler, Tustin), as first-order sections in z^-1:

    I(z) = (bi0 + bi1 z^-1) / (1 - z^-1)
    D(z) = (bd0 + bd1 z^-1) / (1 + ad1 z^-1)

so that each equals python-control's ``sample_system`` of ``Ki/s`` and of
``Kd s/(Tf s + 1)`` by the same method. From rest the previous error is zero, so a
reference step gives the derivative kick a continuous controller gives.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ewbd.config import ControllerParams, Method

__all__ = ["PID", "BatchPID", "ControllerParams", "Method", "integral_coefficients", "derivative_coefficients"]

def integral_coefficients(ki: float, dt_s: float, method: Method) -> tuple[float, float]:
    """(bi0, bi1) of I(z) = (bi0 + bi1 z^-1)/(1 - z^-1) for Ki/s."""
    h = ki * dt_s
    if method == "forward_euler":
        return 0.0, h
    if method == "backward_euler":
        return h, 0.0
    return h / 2.0, h / 2.0


def derivative_coefficients(kd: float, tf: float, dt_s: float, method: Method) -> tuple[float, float, float]:
    """(bd0, bd1, ad1) of D(z) = (bd0 + bd1 z^-1)/(1 + ad1 z^-1) for Kd s/(Tf s + 1)."""
    if method == "forward_euler":  # s -> (z-1)/T; stable only for T < 2 Tf
        b0, a1 = kd / tf, (dt_s - tf) / tf
    elif method == "backward_euler":  # s -> (z-1)/(T z)
        b0, a1 = kd / (tf + dt_s), -tf / (tf + dt_s)
    else:  # s -> 2/T (z-1)/(z+1)
        b0, a1 = 2.0 * kd / (2.0 * tf + dt_s), (dt_s - 2.0 * tf) / (2.0 * tf + dt_s)
    return b0, -b0, a1


class PID:
    """One controller instance; ``update`` is called once per period.

    After ``update`` the terms of that period are in ``p_term_v``, ``i_term_v``,
    ``d_term_v``, the limited output in ``voltage_cmd_v`` and ``saturated`` tells
    whether the limit was active (attributes rather than a result object: the
    loop reads them for logging at no allocation cost).
    """

    def __init__(self, params: ControllerParams, dt_s: float):
        if not dt_s > 0:
            raise ValueError(f"controller period must be > 0, got {dt_s!r}")
        self.params = params
        self.dt_s = dt_s
        self.bi0, self.bi1 = integral_coefficients(params.ki, dt_s, params.integral_method)
        self.bd0, self.bd1, self.ad1 = derivative_coefficients(params.kd, params.tf, dt_s, params.derivative_method)
        self._kp = params.kp
        self._b = params.setpoint_weight
        self._c = 1.0 if params.derivative_on == "error" else 0.0
        self._umin, self._umax = params.output_min_v, params.output_max_v
        self._aw = params.anti_windup
        self._kt = dt_s / params.tracking_time() if self._aw == "back_calculation" else 0.0
        self.reset()

    def retune(self, params: ControllerParams) -> None:
        """New gains/limits while running: coefficients recomputed, the memories (integral,
        filter, previous inputs) kept, so the output moves on from where it is."""
        fresh = PID(params, self.dt_s)
        for name in ("bi0", "bi1", "bd0", "bd1", "ad1", "_kp", "_b", "_c", "_umin", "_umax", "_aw", "_kt"):
            setattr(self, name, getattr(fresh, name))
        self.params = params

    def retune_bumpless(self, params: ControllerParams, setpoint_n: float) -> None:
        """New parameters between two periods without a bump (gain scheduling, ``ewbctl gains``):
        the state is rewritten as the new controller would have left it after the last period,
        with the last period's inputs (``setpoint_n``, and the measurement its error implies)
        and its output: the derivative filter scaled to the new gain (its steady state for the
        slope it sees), the integral taking the rest. So the output continues, and moves on
        as the new controller moves it."""
        kd_old, u = self.params.kd, self.voltage_cmd_v
        self.retune(params)
        r, y = setpoint_n, setpoint_n - self._e_prev
        d = self.d_term_v * (params.kd / kd_old) if kd_old != 0.0 else 0.0
        p = self._kp * (self._b * r - y)
        self.p_term_v, self.d_term_v = p, d
        self.i_term_v = u - p - d
        self._dx_prev = self._c * r - y

    def coefficients(self) -> dict[str, float]:
        return {"kp": self._kp, "bi0": self.bi0, "bi1": self.bi1, "bd0": self.bd0, "bd1": self.bd1,
                "ad1": self.ad1, "dt_s": self.dt_s, "setpoint_weight": self._b, "derivative_weight": self._c}

    def reset(self) -> None:
        """From rest: all memories zero (so a reference step gives the derivative kick)."""
        self._e_prev = 0.0
        self._dx_prev = 0.0
        self.p_term_v = self.i_term_v = self.d_term_v = 0.0
        self.voltage_cmd_v = 0.0
        self.saturated = False

    def initialize(self, setpoint_n: float, measurement_n: float, output_v: float) -> None:
        """Bumpless start at an existing output: no kick, and the next output continues ``output_v``."""
        e = setpoint_n - measurement_n
        self._e_prev = e
        self._dx_prev = self._c * setpoint_n - measurement_n
        self.d_term_v = 0.0
        self.p_term_v = self._kp * (self._b * setpoint_n - measurement_n)
        # the next update adds bi0*e + bi1*e_prev to the integral: pre-subtract so u stays put
        self.i_term_v = output_v - self.p_term_v - (self.bi0 + self.bi1) * e
        self.voltage_cmd_v = output_v
        self.saturated = False

    def resume(self, setpoint_n: float, measurement_n: float, i_term_v: float, d_term_v: float,
               voltage_cmd_v: float) -> None:
        """The memories a period with these inputs, terms and output left behind (replay restarts from
        a logged tick: the tick's record holds the integral, the filter output, both inputs and the
        output that a bumpless retune continues from)."""
        self._e_prev = setpoint_n - measurement_n
        self._dx_prev = self._c * setpoint_n - measurement_n
        self.i_term_v, self.d_term_v = i_term_v, d_term_v
        self.voltage_cmd_v = voltage_cmd_v

    def update(self, setpoint_n: float, measurement_n: float) -> float:
        e = setpoint_n - measurement_n
        p = self._kp * (self._b * setpoint_n - measurement_n)
        i_prev = self.i_term_v
        i = i_prev + self.bi0 * e + self.bi1 * self._e_prev
        dx = self._c * setpoint_n - measurement_n
        d = self.bd0 * dx + self.bd1 * self._dx_prev - self.ad1 * self.d_term_v
        u = p + i + d
        if u > self._umax:
            u_sat = self._umax
        elif u < self._umin:
            u_sat = self._umin
        else:
            u_sat = u
        sat = u_sat != u
        self.p_term_v, self.i_term_v, self.d_term_v = p, i, d
        if sat and self._aw != "none":
            if self._aw == "clamping":
                # conditional integration: hold the integral when it pushes further into the limit
                if (u > u_sat and i > i_prev) or (u < u_sat and i < i_prev):
                    self.i_term_v = i_prev
            else:
                self.i_term_v = i + self._kt * (u_sat - u)
        self._e_prev = e
        self._dx_prev = dx
        self.voltage_cmd_v = u_sat
        self.saturated = sat
        return u_sat


class BatchPID:
    """N controllers updated together (the batched engine's ``PID``): each key of
    ``ControllerParams`` the base value or an array over the samples (the anti-windup mode and
    the derivative placement too). The coefficients come from the same functions as ``PID``'s,
    and ``update`` is ``PID.update`` with each branch a mask (tests/test_engine_batch.py ties
    the two on every sample)."""

    def __init__(self, base: ControllerParams, overrides: Mapping[str, Any], n: int, dt_s: float):
        unknown = sorted(set(overrides) - set(type(base).model_fields))
        if unknown:
            raise KeyError(f"controller has no key {unknown[0]!r}")

        def value(name: str, kind: type = float) -> np.ndarray:
            v = overrides.get(name, getattr(base, name))
            return np.broadcast_to(np.asarray(v, dtype=object if kind is str else kind), (n,))
        kp, ki, kd, tf = value("kp"), value("ki"), value("kd"), value("tf")
        self.bi0, self.bi1 = _by_method(integral_coefficients, value("integral_method", str), ki, dt_s)
        self.bd0, self.bd1, self.ad1 = _by_method(derivative_coefficients, value("derivative_method", str),
                                                  kd, tf, dt_s)
        self._kp, self._b = kp, value("setpoint_weight")
        self._c = np.where(value("derivative_on", str) == "error", 1.0, 0.0)
        self._umin, self._umax = value("output_min_v"), value("output_max_v")
        aw = value("anti_windup", str)
        self._clamping = aw == "clamping"
        tt = _tracking_time(kp, ki, kd, overrides.get("tracking_time_s", base.tracking_time_s), n)
        self._kt = np.where(aw == "back_calculation", dt_s / tt, 0.0)
        self._any_aw = bool(np.any(aw != "none"))
        zeros = np.zeros(n)
        self._e_prev, self._dx_prev = zeros, zeros
        self.p_term_v = self.i_term_v = self.d_term_v = self.voltage_cmd_v = zeros
        self.saturated = np.zeros(n, dtype=bool)

    def update(self, setpoint_n: float, measurement_n: np.ndarray) -> np.ndarray:
        e = setpoint_n - measurement_n
        p = self._kp * (self._b * setpoint_n - measurement_n)
        i_prev = self.i_term_v
        i = i_prev + self.bi0 * e + self.bi1 * self._e_prev
        dx = self._c * setpoint_n - measurement_n
        d = self.bd0 * dx + self.bd1 * self._dx_prev - self.ad1 * self.d_term_v
        u = p + i + d
        u_sat = np.minimum(np.maximum(u, self._umin), self._umax)
        sat = u_sat != u
        self.p_term_v, self.d_term_v = p, d
        if self._any_aw and sat.any():  # (most ticks saturate nowhere: the branches then change nothing)
            # back-calculation where configured (kt 0 elsewhere: i + 0 * (u_sat - u) is i); conditional
            # integration holds the integral where it would push further into the limit
            hold = sat & self._clamping & (((u > u_sat) & (i > i_prev)) | ((u < u_sat) & (i < i_prev)))
            i = np.where(hold, i_prev, i + self._kt * (u_sat - u))
        self.i_term_v = i
        self._e_prev, self._dx_prev = e, dx
        self.voltage_cmd_v, self.saturated = u_sat, sat
        return u_sat


def _by_method(coefficients, methods: np.ndarray, *args) -> tuple[np.ndarray, ...]:
    """``coefficients(*args, dt_s, method)`` per sample, grouped by discretization method."""
    *gains, dt_s = args
    out = None
    for method in np.unique(methods):
        sel = methods == method
        part = coefficients(*(g[sel] for g in gains), dt_s, method)
        if out is None:
            out = [np.zeros(len(methods)) for _ in part]
        for o, v in zip(out, part):
            o[sel] = v
    return tuple(out)


def _tracking_time(kp: np.ndarray, ki: np.ndarray, kd: np.ndarray, tracking_time_s, n: int) -> np.ndarray:
    """``ControllerParams.tracking_time`` per sample (given, else sqrt(Ti Td), else 0.1 s)."""
    if tracking_time_s is not None:
        return np.broadcast_to(np.asarray(tracking_time_s, dtype=float), (n,))
    ok = (kp > 0) & (ki > 0) & (kd > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = ((kp / ki) * (kd / kp)) ** 0.5
    return np.where(ok, tt, 0.1)
