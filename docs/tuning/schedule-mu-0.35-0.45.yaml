# Gain sets for scheduling over pad friction: one `ewbd tune --mu X --set tuning.local_method=nelder_mead
# --set tuning.local_evaluations=150` (otherwise the defaults: 2dof, itae, the reference targets) per mu,
# on the reference plant at 1 kHz (tests/test_tune.py reproduces the mu 0.425 set). Merge over the config (`--config`)
# to switch them on; README: Gain scheduling. Per set (tuned at its own mu, full 10,217 N step):
#   mu 0.350: rise 152.6 ms, overshoot 1.04 %, settling 553 ms, GM 19.1 dB, PM 42.8 deg
#   mu 0.400: rise 126.0 ms, overshoot 1.64 %, settling 453 ms, GM 24.7 dB, PM 31.0 deg
#   mu 0.425: rise 181.0 ms, overshoot 1.80 %, settling 643 ms, GM 21.7 dB, PM 45.5 deg
#   mu 0.450: rise 159.2 ms, overshoot 2.62 %, settling 623 ms, GM 15.9 dB, PM 47.6 deg
# Nelder-Mead, not the default (1+20) refinement: re-tuned with that, the sets are up to 6 % worse in
# ITAE at a single mu and fail the mu ramp of tests/test_scheduling.py (5.04 % overshoot, 962 ms
# settling on the step at mu ~0.44).
scheduling:
  enabled: true
  sets:
    - mu: 0.35
      controller: {kp: 0.0006675, ki: 0.0006254, kd: 6.432e-05, tf: 0.005003, setpoint_weight: 1.255, derivative_on: error, anti_windup: back_calculation}
    - mu: 0.4
      controller: {kp: 0.001233, ki: 0.0007493, kd: 0.0001162, tf: 0.001, setpoint_weight: 0.9577, derivative_on: error, anti_windup: none}
    - mu: 0.425
      controller: {kp: 0.0005573, ki: 0.0008272, kd: 4.547e-05, tf: 0.004338, setpoint_weight: 0.8249, derivative_on: error, anti_windup: clamping}
    - mu: 0.45
      controller: {kp: 0.0005033, ki: 0.0004488, kd: 4.527e-05, tf: 0.01097, setpoint_weight: 0.8944, derivative_on: error, anti_windup: clamping}
