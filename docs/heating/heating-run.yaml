# The heating run (issue 23; README: The heating run): a pad that heats on a rotating disc, under the
# gain schedule and its self-locking guard. With docs/heating/heating-profile.yaml (10 full applications
# of 3 s, 10 s apart):
#   ewbd run --fast --config docs/heating/heating-run.yaml --profile docs/heating/heating-profile.yaml --log x.mcap
# Heat: each application puts P = 2 mu F omega r_eff = 39 kW (mu 0.35, 50 rad/s) into disc and pads, s_pad
# = 5 % of it into the pad (C = 500 J/K): about 12 K per application; RC = 1000 s to cool. With k_T =
# 0.0018 /K the plant's mu goes from 0.35 to 0.428 at the end of the 10th application (pad at 148 C).
# docs/heating/heating-run-hot.yaml is this file with a hotter pad (k_T 0.0025 /K): it would self-lock.
plant:
  pad_thermal_enabled: true
  pad_heat_capacity_j_per_k: 500.0     # C
  pad_thermal_resistance_k_per_w: 2.0  # R, pad to ambient
  pad_heat_share: 0.05                 # s_pad
  pad_effective_radius_m: 0.11         # r_eff
  ambient_temp_c: 25.0
  mu_ref_temp_c: 25.0
  mu_temp_coeff_per_k: 0.0018          # k_T
  mu_fade_temp_c: null                 # no fade
rig:
  disc_speed_radps: 50.0               # constant (the dynamometer holds the speed)
scheduling:
  enabled: true
  # docs/tuning/schedule-mu-0.35-0.45.yaml's sets, the first one re-tuned over mu 0.35 and 0.39:
  # `ewbd tune --mu 0.35 0.39 --set tuning.local_method=nelder_mead --set tuning.local_evaluations=150`.
  # The shipped mu 0.35 set settles in more than 1.0 s beyond mu 0.375 (1083 ms at 0.38), below its switch to
  # the 0.40 set (at an estimate of 0.38: the midpoint plus the hysteresis), and the heating run's 5th
  # application (mu 0.380) misses by 160 ms with it; this one holds overshoot <= 8 % and settling <= 1.0 s to
  # mu 0.415.
  sets:
    - mu: 0.35
      controller: {kp: 0.0006533, ki: 0.001461, kd: 5.491e-05, tf: 0.008444, setpoint_weight: 0.8387, derivative_on: error, anti_windup: clamping}
    - mu: 0.4
      controller: {kp: 0.001233, ki: 0.0007493, kd: 0.0001162, tf: 0.001, setpoint_weight: 0.9577, derivative_on: error, anti_windup: none}
    - mu: 0.425
      controller: {kp: 0.0005573, ki: 0.0008272, kd: 4.547e-05, tf: 0.004338, setpoint_weight: 0.8249, derivative_on: error, anti_windup: clamping}
    - mu: 0.45
      controller: {kp: 0.0005033, ki: 0.0004488, kd: 4.527e-05, tf: 0.01097, setpoint_weight: 0.8944, derivative_on: error, anti_windup: clamping}
  # the guard trips early enough for the release to take the force off before the disc, still turning,
  # heats the pad to tan(alpha). The fault releases actively (safety.self_lock_release_*: the controller
  # on 0 N, ~0.28 s from full force); with it 0.01 already protected this hot pad, and 0.025 every pad
  # tried up to k_T 0.0045. With the 0 V release (self_lock_release_s: 0) the wedge backs out at a speed
  # proportional to tan(alpha) - mu (half the force in 3.6 s at a gap of 0.01) and only 0.025 held
  # (README: The heating run). The default is 0.002, which the estimate's lag outruns.
  self_lock_margin_mu: 0.025
