# ewbd configuration: the reference build (../shared/reference-design.md).
# Every key is listed here; a config file given with --config overrides any subset,
# and --set KEY=VALUE overrides single keys (dotted, e.g. --set plant.mu=0.4).
plant:
  geometry: optimized            # optimized (beta = alpha) | normal (beta = 0)
  mu: 0.35                       # pad friction coefficient (FF pads: 0.35 .. 0.45)
  alpha_deg: 24.5                # wedge angle
  motor_resistance_ohm: 0.4781   # R_m
  motor_inductance_h: 0.0230     # L_m
  motor_back_emf_v_s_per_rad: 0.0158       # K_e
  motor_torque_constant_nm_per_a: 0.0156   # K_t
  motor_inertia_kg_m2: 7.094e-5  # J_m (misprint 2 corrected)
  motor_friction_nm_s_per_rad: 1.9175e-5   # D_m
  gear_ratio: 24.0               # 24:1 reduction, N_a = 1/24
  lead_m: 0.003                  # L_a
  screw_stiffness_n_per_m: 750.0e6         # K_a
  screw_damping_n_s_per_m: 9.3279e-5       # D_a
  screw_efficiency: 0.63         # eta
  wedge_mass_kg: 0.3             # M_w
  caliper_stiffness_n_per_m: 44.8385e6     # K_cal
  brake_factor_warn_above: 20.0  # warn near self-locking (C* is 173 at mu 0.45)
  air_gap_enabled: false         # extension: 0.5 mm gap before pad contact, lift-off on release
  air_gap_m: 0.0005
  mu_table: null                 # extension: [[t_s, mu], ...] friction over time, replaces mu
  # extension: the screw's efficiency by direction (README: Plant extensions). Driving, the screw
  # terms are divided by screw_efficiency (eta_f); back-driven, multiplied by eta_b from the geometry:
  # tan(lambda) = lead_m / (pi d_m), eta_f = tan(lambda) / tan(lambda + phi), eta_b = tan(lambda - phi) / tan(lambda)
  screw_efficiency_by_direction: false
  screw_mean_diameter_m: 0.010   # d_m (a Tr12x3 screw): eta_b = 0.419 at eta_f 0.63
  screw_mode_switch_ticks: 3     # the mode switches once the power through the screw has kept the
  screw_mode_switch_speed_radps: 1.0  #   other sign this many steps and |omega_m| exceeds this
  # extension: pad friction that moves, mu = mu_base(t) f_T(T) f_wet(t) s(omega_disc) (README: Plant extensions)
  pad_thermal_enabled: false     # lumped pad: C dT/dt = s_pad P - (T - T_amb)/R, P = 2 mu F_c omega_disc r_eff
  pad_heat_capacity_j_per_k: 500.0    # C
  pad_thermal_resistance_k_per_w: 2.0  # R, pad to ambient (R C = 1000 s)
  pad_heat_share: 0.05           # s_pad: most of the heat goes into the disc
  pad_effective_radius_m: 0.11   # r_eff
  ambient_temp_c: 25.0           # T_amb, and the pad at rest
  mu_ref_temp_c: 25.0            # T_ref: f_T = 1 + k_T (T - T_ref)
  mu_temp_coeff_per_k: 0.001     # k_T
  mu_fade_temp_c: null           # T_fade: beyond it f_T falls by mu_fade_coeff_per_k per K (null: no fade)
  mu_fade_coeff_per_k: 0.002
  wet_table: null                # [[t_s, f_wet], ...] (water: f_wet < 1); null: dry
  mu_low_speed_radps: null       # omega_s of s = tanh(omega_disc / omega_s); null: off (s = 1)

rig:                             # the rig around the brake: config-only on the rig today (the model plant uses it)
  disc_speed_radps: 0.0          # a constant or [[t_s, radps], ...]; heats the pad (plant.pad_thermal_enabled)

sensors:
  encoder_counts_per_rev: 4096
  load_cell_gain: 1.0
  load_cell_offset_n: 0.0
  load_cell_noise_std_n: 0.0
  current_gain: 1.0
  current_offset_a: 0.0
  current_noise_std_a: 0.0
  noise_seed: 1

controller:
  kp: 2.89e-4                    # V/N
  ki: 6.06e-4                    # V/(N s)
  kd: 2.97e-5                    # V s/N
  tf: 0.0325                     # s
  integral_method: tustin        # forward_euler | backward_euler | tustin
  derivative_method: tustin
  output_min_v: -12.0
  output_max_v: 12.0
  anti_windup: none              # none (the reference) | clamping | back_calculation
  tracking_time_s: null          # back-calculation Tt; null: sqrt(Ti*Td)
  derivative_on: error           # error (the reference) | measurement
  setpoint_weight: 1.0           # b in Kp*(b*r - y)

loop:
  rate_hz: 1000.0
  auto_arm: true                 # `ewbd run` arms once the driver is healthy (`ewbd serve` never does)
  arm_gate:                      # arming waits for an on-time loop (README: Arming); --fast is always on time
    window_s: 1.0                # judged over the loop's last second (0: no gate, arm at once)
    max_overrun_share: 0.01      # at most 1 % of the ticks in it overran ...
    max_gap_periods: 5           # ... and no gap between two ticks was longer than 5 periods
  status_interval_s: 0.25
  realtime:                      # applied to the loop thread only; each failure is reported, never ignored
    sched_fifo_priority: null    # e.g. 80 (needs CAP_SYS_NICE)
    cpu_affinity: null           # e.g. [1]
    mlockall: false              # needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK
    gc: freeze                   # freeze | disable | none: the garbage collector around the loop
    cpu_dma_latency_us: null     # e.g. 0: no deep CPU idle states while running (as cyclictest does)

logging:
  directory: runs                # `ewbd run` without --log writes runs/ewbd-<UTC time>.mcap
  batch_ticks: 100               # ticks per record batch handed to the writer process
  max_queued_batches: 64         # bounded queue; a full queue drops the batch, counted (never in --fast)

can:
  channel: null                  # null: can0 (--backend socketcan) or vcan0 (--backend vcan)
  bitrate: 1000000
  heartbeat_wait_s: 5.0
  telemetry_timeout_s: 0.005
  heartbeat_timeout_s: 0.1
  command_timeout_s: 0.02

safety:                          # each detection leads to the safe state: 0 V, then output disabled
  max_force_n: 15000.0           # load cell reading beyond this (either sign)
  max_current_a: 30.0            # the driver's current range
  max_motor_speed_radps: 800.0   # from the encoder (no-load speed at 12 V is ~733 rad/s)
  min_travel_rad: -20.0          # encoder angle (motor shaft) outside the wedge travel
  max_travel_rad: 150.0          #   (full force is ~28 rad in contact; the 0.5 mm gap adds ~61 rad)
  e2e_error_limit: 3             # CRC errors, stale counters or counter jumps within the window
  e2e_error_window_s: 0.1
  plausibility_band_n: 500.0     # force vs the force the encoder angle implies through the model
  plausibility_band_fraction: 0.2
  plausibility_time_s: 0.02      # residual beyond the band this long: seized wedge, broken load cell
  max_consecutive_overruns: 50   # ticks in a row that each overran (a single long stall is one overrun)
  experiment_force_margin_n: 300.0  # an ident-* experiment's force beyond its plan (0 N off the disc) by this stops it
  self_lock_release_force_n: 200.0  # a self_locking fault (the mu estimate near tan alpha) releases actively first:
  self_lock_release_s: 1.0       #   the controller on 0 N until the force is below this [N] or this long [s] passed,
                                 #   whichever first, then 0 V, output disabled (0 s: at once; README: Safety)

service:                         # `ewbd serve` (systemd/ewbd.service), driven with `ewbctl`
  backend: sim                   # the rig: socketcan (can.channel can0)
  socket: /run/ewbd/control.sock # RuntimeDirectory=ewbd
  socket_mode: "0660"
  socket_group: null             # null: the service's own group
  max_clients: 64
  client_timeout_s: 10.0
  max_requests_per_s: 1000.0     # all clients together: the server thread's share of the CPU (and the GIL)
  request_timeout_s: 2.0
  arm_wait_s: 1.5                # `ewbctl arm` while the arming gate is closed waits this long for it (< request_timeout_s)
  min_setpoint_n: 0.0
  max_setpoint_n: 10217.0        # setpoints and profile forces outside are refused
  max_profile_points: 100000
  max_profile_duration_s: 3600.0
  settable:                      # `ewbctl set KEY VALUE` and `ewbctl gains FILE`, only within [min, max]
    controller.kp: [0.0, 3.0e-3]   # (wide enough for a robust tuning: ewbd tune's bounds)
    controller.ki: [0.0, 2.0e-2]
    controller.kd: [0.0, 3.0e-4]
    controller.tf: [1.0e-3, 0.2]
    controller.setpoint_weight: [0.0, 1.5]
    controller.output_min_v: [-12.0, 0.0]
    controller.output_max_v: [0.0, 12.0]
    controller.tracking_time_s: [1.0e-4, 10.0]
  log_rotate_minutes: 60.0       # a new MCAP every hour ...
  log_rotate_mb: 512.0           # ... or at this size, whichever first (and on `ewbctl log rotate`)
  log_keep_days: 30.0            # older MCAP files in logging.directory are deleted ...
  log_keep_gb: 20.0              # ... and the oldest while the total exceeds this
  live_view: false               # Foxglove live view (WebSocket); the unit needs systemd/ewbd.service.d/live-view.conf
  live_host: 127.0.0.1           # loopback only by default
  live_port: 8765
  live_control: off              # off | safe (E-stop, disarm, status) | full: Foxglove services and parameters
  live_control_remote: false     # with control on, live_host must be loopback unless this is true (no authentication)

design:                          # the sizing step of reference section 4
  braking_force_n: 7152.0
  sizing_efficiency: 0.65        # as published for the torque step
  sizing_gear_ratio: 1.0         # N_a = 1 as published: torque at the screw
  travel_m: 0.001                # G_w: gap plus clamping travel, normal to the disc
  apply_time_s: 0.2              # tau

tuning:                          # `ewbd tune` and `ewbd robustness` (README: Controller tuning)
  mu: [0.35, 0.40, 0.45]         # friction values of a tuning; several: robust (worst case over the set)
  geometries: null               # null: plant.geometry; e.g. [optimized, normal] for both
  robustness_mu: [0.30, 0.35, 0.40, 0.45]   # `ewbd robustness` without --mu
  objective: itae                # itae | iae | settling (the worst case over the set is minimized)
  structure: 2dof                # pid: kp ki kd tf | 2dof: also setpoint_weight, derivative on measurement, clamping
  step_force_n: 10217.0          # the full-demand step the targets apply to
  hold_s: 2.0                    # simulated after the step (as `ewbd run`'s default step:10217)
  max_overshoot_pct: 5.0
  max_rise_time_s: 0.2           # 10-90 %
  max_settling_time_s: 0.8       # 2 % band; null: not a constraint
  max_steady_state_error_pct: 0.2  # |sse| (mean over the last 10 % of the hold) in % of the step
  max_voltage_v: 12.0            # |command| for the full step; limiting is allowed (its time is reported)
  max_time_at_limit_s: null      # null: any time at the limit is allowed
  min_gain_margin_db: 6.0        # on the sampled loop (ZOH plant x discrete controller)
  min_phase_margin_deg: 30.0     # 45 is out of reach with rise <= 0.2 s over mu 0.35..0.45 (README)
  bounds:                        # search ranges [min, max]; kp ki kd tf on a log scale
    kp: [1.0e-5, 3.0e-3]
    ki: [1.0e-5, 2.0e-2]
    kd: [1.0e-7, 3.0e-4]
    tf: [1.0e-3, 0.2]
    setpoint_weight: [0.0, 1.5]
  generations: 40                # differential evolution: generations ...
  population: 40                 # ... and candidates per generation
  local_evaluations: 800         # candidates of the local refinement of the best (0: none)
  local_method: evolution        # evolution: (1+20) rounds, each one batch | nelder_mead: one at a time (README)
  seed: 1
  workers: null                  # processes; null: one per CPU

scheduling:                      # gain scheduling over pad friction (README: Gain scheduling); off by default
  enabled: false
  sets: []                       # [{mu: 0.35, controller: {kp: ..., ki: ...}}, ...] in increasing mu
  estimator_time_constant_s: 0.2 # low-pass of measured current and force
  estimator_min_force_n: 1000.0  # estimate only while holding at least this force ...
  estimator_max_motor_speed_radps: 5.0  # ... near standstill (a static relation)
  switch_hysteresis_mu: 0.005    # switch once the estimate is this far past the midpoint of two sets
  self_lock_margin_mu: 0.002     # an estimate within this of tan(alpha) (0.4557) latches a fault
