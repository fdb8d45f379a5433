# The reference test programme (README: The reference test programme) as a campaign: the paper's
# goals as limits, at pad friction mu 0.35, 0.40 and 0.45, with the reference gains (the
# defaults, ../shared/reference-design.md) and with the robust gains (docs/tuning/).
#
#   ewbd campaign docs/campaigns/programme.yaml --backend sim --fast
#
# Limits are OpenHTF's in_range: outside [minimum, maximum] FAIL, inside it but outside
# [marginal_minimum, marginal_maximum] MARGINAL, else PASS. "Overshoot <= 5 %, marginal up to
# 5.5 %" is maximum 5.5 with marginal_maximum 5.0.
campaign: reference-programme
description: the reference test programme against the paper's goals, reference vs robust gains
metadata:
  rig: model plant (ewbd sim backend)
  operator: ewbd maintainers
  dut: EWB reference build (optimized geometry)
  pad: FF pads, mu 0.35 .. 0.45
  notes: shipped with ewbd (docs/campaigns/programme.yaml)
on_fault: stop
defaults:
  profile: programme
  limits:
    apply:
      overshoot_pct: {maximum: 5.5, marginal_maximum: 5.0}
      rise_time_s: {maximum: 0.2}
      settling_time_s: {maximum: 0.8}
      peak_voltage_v: {maximum: 12.0}
    run:
      faults: {maximum: 0}
      dropped_ticks: {maximum: 0}
regression:
  default: {pct: 5}
  tolerances:
    overshoot_pct: {abs: 0.25}
    steady_state_error_n: {abs: 2.0}
cases:
  - id: reference
    matrix:
      plant.mu: [0.35, 0.40, 0.45]
  - id: robust
    gains: ../tuning/robust-mu-0.35-0.45.yaml
    matrix:
      plant.mu: [0.35, 0.40, 0.45]
