# /etc/ewbd/ewbd.yaml: the config of `ewbd serve` (systemd/ewbd.service).
# Merged over ewbd/defaults/ewbd.yaml: list only what differs from the reference build.
# Unknown keys are rejected. Check a file with `ewbd design --config /etc/ewbd/ewbd.yaml`.

loop:
  rate_hz: 1000.0
  auto_arm: false                # `ewbd serve` never arms by itself anyway: `ewbctl arm`
  arm_gate:                      # `ewbctl arm` waits (service.arm_wait_s) for an on-time loop (README: Arming)
    window_s: 1.0                # over the last second: at most 1 % of the ticks overran, no gap > 5 periods
  status_interval_s: 0.25        # also the period of the STATUS= line in `systemctl status ewbd`
  realtime:                      # allowed by the unit: LimitRTPRIO=90, LimitMEMLOCK=infinity, CAP_SYS_NICE/IPC_LOCK
    sched_fifo_priority: 80      # the loop thread only (the control socket thread stays SCHED_OTHER)
    cpu_affinity: [1]            # an isolated CPU if the rig has one (isolcpus=1 / nohz_full=1)
    mlockall: true
    gc: freeze

rig:                             # config only on the rig (ewbd does not drive the dynamometer): recorded
  disc_speed_radps: 0.0          #   in each log's config; the model plant (backend sim) heats its pad with it

logging:
  directory: /var/log/ewbd       # LogsDirectory=ewbd: the only writable place besides /var/lib/ewbd and /run/ewbd
  batch_ticks: 100
  max_queued_batches: 64

can:
  channel: can0                  # systemd/network/80-can0.network brings it up at 1 Mbit/s
  bitrate: 1000000

service:
  backend: socketcan             # the driver board on can.channel
  socket: /run/ewbd/control.sock # RuntimeDirectory=ewbd
  socket_mode: "0660"
  socket_group: null             # null: the service's own group (Group=ewbd in the unit)
  max_setpoint_n: 10217.0        # setpoint/profile forces outside are refused
  settable:                      # `ewbctl set KEY VALUE` / `ewbctl gains FILE`, within [min, max]
    controller.kp: [0.0, 3.0e-3]
    controller.ki: [0.0, 2.0e-2]
    controller.kd: [0.0, 3.0e-4]
    controller.tf: [1.0e-3, 0.2]
    controller.setpoint_weight: [0.0, 1.5]
    controller.output_min_v: [-12.0, 0.0]
    controller.output_max_v: [0.0, 12.0]
    controller.tracking_time_s: [1.0e-4, 10.0]
  log_rotate_minutes: 60         # a new MCAP every hour ...
  log_rotate_mb: 512             # ... or at this size, whichever first
  log_keep_days: 30              # older MCAP files in logging.directory are deleted
  log_keep_gb: 20                # ... and the oldest while the total exceeds this

# Tuned gains: `ewbd tune --write tuned.yaml` writes a controller: section to merge here (README:
# Controller tuning), e.g. docs/tuning/robust-mu-0.35-0.45.yaml (robust over mu 0.35..0.45). Its ki
# (2.45e-3) is within the service.settable range above: apply it with `ewbctl gains FILE.yaml`.
