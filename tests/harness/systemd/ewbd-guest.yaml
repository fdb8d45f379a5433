# The systemd harness's edit of /etc/ewbd/ewbd.yaml (README "Installing on a bench PC", step 3):
# merged over docs/ewbd.example.yaml by install.sh inside the guest. Only what the User-Mode-Linux
# guest needs: it has ONE CPU and every system call costs 30-75 us, so two Python processes on a
# vcan hold ~200 Hz, and it stalls now and then for tens to hundreds of ms. The rate as in
# tests/test_vcan_e2e.py and tests/test_faults_vcan.py, the CAN timeouts above theirs (below).
# Never the rig's settings.
loop:
  rate_hz: 100.0                 # at 200 Hz (the vcan tests' rate) the guest overran 8-12 % of its ticks even on
                                 # an idle host, no headroom: on a loaded host the firmware-sim was starved
                                 # for 0.5-1.1 s while armed (faults). 100 Hz halves the load of both processes
  arm_after_ticks: 10            # the rig's 100 ticks at 1 kHz are 0.1 s; 10 ticks are 0.1 s at 100 Hz
  realtime:
    cpu_affinity: [0]            # the guest's only CPU (the example's [1] does not exist there)
can:
  # rig: 0.005 / 0.1 / 0.02 (the board's command watchdog); the vcan tests use 0.25 / 0.5 / 0.25.
  # Under systemd the guest also runs journald, udev and networkd, and when the host is loaded the
  # whole guest is descheduled: telemetry gaps of 262 ms and 502 ms were measured here while armed.
  # Not more than this: with a 1 s telemetry timeout the PID integrated over a frozen force for
  # up to 1 s and the motor speed limit tripped (-825 rad/s) when the telemetry came back.
  telemetry_timeout_s: 0.5
  heartbeat_timeout_s: 1.0
  heartbeat_wait_s: 20.0         # python starts slowly in the guest: the firmware-sim's first heartbeat
  command_timeout_s: 0.5         # the firmware-sim's command watchdog
