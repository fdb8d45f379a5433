# The systemd harness's edit of /etc/ewbd/ewbd.yaml (README "Installing on a bench PC", step 3):
# merged over docs/ewbd.example.yaml by install.sh inside the guest. Only what the User-Mode-Linux
# guest needs: it has ONE CPU and every system call costs 30-75 us, so two Python processes on a
# vcan hold ~200 Hz, and it stalls now and then for tens to hundreds of ms. Never the rig's settings.
#
# The rate, the arming gate and the CAN timeouts are NOT here: they depend on how fast the guest is,
# so install.sh merges a second edit over this one, derived from the guest's measured speed by
# tests/harness/speed.py (systemd_settings: these nominal values, scaled):
# - loop.rate_hz 100: at 200 Hz (the vcan tests' rate) the guest overran 8-12 % of its ticks even on
#   an idle host, no headroom: on a loaded host the firmware-sim was starved for 0.5-1.1 s while
#   armed (faults). 100 Hz halves the load of both processes;
# - the arming gate: on time for 0.1 s (the rig's 100 ticks at 1 kHz);
# - can: telemetry 0.5 s / heartbeat 1 s / heartbeat wait 20 s / the firmware-sim's command watchdog
#   0.5 s (rig: 0.005 / 0.1 / - / 0.02; the vcan tests use 0.25 / 0.5 / 20 / 0.25). Under systemd the
#   guest also runs journald, udev and networkd, and when the host is loaded the whole guest is
#   descheduled: telemetry gaps of 262 ms and 502 ms were measured here while armed. With a 1 s
#   telemetry timeout at 100 Hz the PID integrated over a frozen force for up to 1 s and the motor
#   speed limit tripped (-825 rad/s) when the telemetry came back.
loop:
  realtime:
    cpu_affinity: [0]            # the guest's only CPU (the example's [1] does not exist there)
