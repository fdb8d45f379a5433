"""`ewbd serve`: pieces of the service mode (sd_notify + watchdog, the control socket, its protocol)."""

DEFAULT_SOCKET = "/run/ewbd/control.sock"
DEFAULT_CONFIG = "/etc/ewbd/ewbd.yaml"
