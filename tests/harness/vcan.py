"""Obtain a SocketCAN virtual CAN interface (vcan) for tests.

Order of preference (see tests/harness/README.md):

a. native: the interface already exists and is up on this machine, or we are root
   and ``ip link add dev <if> type vcan && ip link set up <if>`` succeeds (then the
   interface is deleted again by :meth:`VcanEnvironment.close`);
b. ``uml``: a User-Mode-Linux kernel booted per command by ``with-vcan.sh`` (the
   kernel is fetched once from Debian's archive into a per-user cache);
c. none, with the exact reason.

Usage::

    env = find_vcan("vcan0")
    if env is None:
        print(last_reason())
    else:
        cp = env.run(["bash", "-c", "candump -L -n 1 vcan0 & sleep 0.2; cansend vcan0 123#11; wait"],
                     timeout_s=10)
        env.close()

Every :meth:`VcanEnvironment.run` call in ``uml`` mode boots a fresh guest (~0.6 s),
so everything that must talk over the bus in one scenario goes into one command
(typically a ``bash -c`` script that starts several processes).

Environment knobs:
    EWBD_VCAN_MODE           auto (default) | native | uml   (force one way)
    EWBD_VCAN_SETUP_TIMEOUT  seconds allowed for the first UML kernel download (600)
    EWBD_VCAN_BOOT_ALLOWANCE seconds added to timeout_s for guest boot/shutdown (3)
    VCAN_UML_CACHE, VCAN_UML_SUITE, VCAN_UML_MIRROR, VCAN_UML_MEM, VCAN_RMEM, ...
                             passed through to with-vcan.sh / setup-uml.sh
"""

from __future__ import annotations

import atexit
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from tests.harness.speed import GuestSpeed, GuestTiming

HARNESS_DIR = Path(__file__).resolve().parent

# ARPHRD_CAN from <linux/if_arp.h>; IFF_UP from <net/if.h>
_ARPHRD_CAN = 280
_IFF_UP = 0x1

# with-vcan.sh prints this when the guest produced no exit status of the command
_GUEST_NO_RESULT = "with-vcan: guest ended without a result"

_last_reason: str = ""
#: measured speeds by (kind, interface): once per process (a pytest session), whichever module's
#: fixture or environment asks first
_speeds: dict[tuple[str, str], GuestSpeed] = {}


class VcanHarnessError(RuntimeError):
    """The harness itself failed (guest did not boot/finish), not the command."""

    def __init__(self, message: str, completed: subprocess.CompletedProcess | None = None):
        super().__init__(message)
        self.completed = completed


def default_cache_dir() -> Path:
    if os.environ.get("VCAN_UML_CACHE"):
        return Path(os.environ["VCAN_UML_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ewbd-vcan-uml"


def _env_float(name: str, default: float) -> float:
    try:
        return float(os.environ.get(name, "") or default)
    except ValueError:
        return default


def _tail(text: str, lines: int = 4) -> str:
    kept = [ln.strip() for ln in (text or "").strip().splitlines() if ln.strip()]
    return " | ".join(kept[-lines:]) or "(no output)"


def _run_group(argv, timeout_s, env=None, cwd=None, grace_s=5.0) -> subprocess.CompletedProcess:
    """subprocess.run with stdin=/dev/null and captured text output, but on timeout
    the whole process group (grandchildren of a ``bash -c`` script too) is ended,
    so that no background process keeps the pipes open."""
    proc = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        env=env, cwd=cwd, text=True, errors="replace", start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                out, err = proc.communicate(timeout=grace_s)
                break
            except subprocess.TimeoutExpired:
                continue
        else:
            out, err = "", ""
        raise subprocess.TimeoutExpired(argv, timeout_s, output=out, stderr=err) from None
    # a background process left behind by a script: end it (same group)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


@dataclass
class VcanEnvironment:
    """A place where ``interface`` is a working vcan.

    kind: "native" (the host kernel's vcan) or "uml" (a User-Mode-Linux guest per run).
    """

    kind: str
    interface: str = "vcan0"
    description: str = ""
    created: bool = False  # native only: we created the interface, close() deletes it
    cache_dir: Path | None = None  # uml only
    harness_dir: Path = HARNESS_DIR
    setup_s: float = 0.0  # time find_vcan spent obtaining it (incl. a UML boot check)
    last_run_s: float = 0.0  # wall time of the latest run()
    _closed: bool = field(default=False, repr=False)
    _speed: GuestSpeed | None = field(default=None, repr=False)

    # ---------------------------------------------------------------- speed
    @property
    def speed(self) -> GuestSpeed:
        """Where the commands run, measured once a session (tests/harness/speed.py: ~1.5 s and one boot):
        the guest tests' rates, run lengths and timeouts come from it (``scaled``, ``rate_hz_for``)."""
        if self._speed is None:
            key = (self.kind, self.interface)
            if key not in _speeds:
                cp = self.run([sys.executable, str(HARNESS_DIR / "speed.py"), self.interface], timeout_s=60)
                if cp.returncode != 0:
                    raise VcanHarnessError(f"speed probe failed (rc={cp.returncode}): {_tail(cp.stderr)}", cp)
                _speeds[key] = GuestSpeed.from_json(cp.stdout)
            self._speed = _speeds[key]
        return self._speed

    def remeasure(self) -> GuestSpeed:
        """Measure again, for the rest of the session: a test that records again because the guest's
        timing spoiled a run takes the slower of the session's figure and the one of now (the host's
        load changes over a session: factors of 1.4 and 2.4 were measured minutes apart here; a rate
        too low costs a little test time, one too high the run)."""
        key = (self.kind, self.interface)
        before = _speeds.pop(key, None)
        self._speed = None
        now = self.speed
        if before is not None and before.factor > now.factor:
            _speeds[key] = self._speed = before
        return self._speed

    def scaled(self, seconds: float) -> float:
        """A duration or timeout that holds on the reference guest, for this one."""
        return self.speed.scaled(seconds)

    def rate_hz_for(self, nominal_hz: float) -> float:
        """The loop rate here of a run that holds ``nominal_hz`` on the reference guest."""
        return self.speed.rate_hz_for(nominal_hz)

    def timing(self, **nominal) -> GuestTiming:
        """A vcan run's rate, timeouts and arming gate here, from the nominal values
        (``GuestTiming.derive``'s keywords)."""
        return GuestTiming.derive(self.speed, **nominal)

    # ------------------------------------------------------------------ run
    def run(self, argv: list[str], timeout_s: float, env: dict | None = None,
            cwd: str | os.PathLike | None = None) -> subprocess.CompletedProcess:
        """Run ``argv`` where the interface is up; stdin is /dev/null, stdout and
        stderr are captured as text, returncode is the command's.

        native: the command runs on the host as the current user.
        uml: the command runs as root inside a fresh guest (host filesystem, same
        cwd and environment); ``timeout_s`` bounds the guest run plus
        EWBD_VCAN_BOOT_ALLOWANCE seconds for its boot and shutdown.

        Raises subprocess.TimeoutExpired when the time runs out (either kind), and
        VcanHarnessError when the guest itself failed (uml).
        """
        if self._closed:
            raise VcanHarnessError("VcanEnvironment already closed")
        argv = [os.fspath(a) for a in argv]
        run_env = dict(os.environ if env is None else env)
        t0 = time.monotonic()
        try:
            if self.kind == "native":
                return _run_group(argv, timeout_s, env=run_env, cwd=cwd)
            return self._run_uml(argv, timeout_s, run_env, cwd)
        finally:
            self.last_run_s = time.monotonic() - t0

    def run_script(self, script: str, timeout_s: float, env: dict | None = None,
                   cwd: str | os.PathLike | None = None) -> subprocess.CompletedProcess:
        """Shorthand for ``run(["bash", "-c", script], ...)``."""
        return self.run(["bash", "-c", script], timeout_s, env=env, cwd=cwd)

    def _run_uml(self, argv, timeout_s, run_env, cwd) -> subprocess.CompletedProcess:
        allowance = _env_float("EWBD_VCAN_BOOT_ALLOWANCE", 3.0)
        if self._speed is not None:  # a slower guest boots and shuts down slower too
            allowance = self._speed.scaled(allowance)
        guest_timeout = max(float(timeout_s), 0.1) + allowance
        # with-vcan.sh forwards its whole environment into the guest; its own knobs
        # are harmless there.
        run_env["VCAN_TIMEOUT"] = f"{guest_timeout:.3f}"
        run_env["VCAN_IFACES"] = self.interface
        if self.cache_dir is not None:
            run_env["VCAN_UML_CACHE"] = str(self.cache_dir)
        wrapper = ["bash", str(self.harness_dir / "with-vcan.sh"), *argv]
        # backstop beyond with-vcan.sh's own `timeout -k 10`
        cp = _run_group(wrapper, guest_timeout + 20, env=run_env, cwd=cwd)
        cp = subprocess.CompletedProcess(argv, cp.returncode, cp.stdout, cp.stderr)
        if _GUEST_NO_RESULT in cp.stderr:
            if cp.returncode == 124:
                raise subprocess.TimeoutExpired(argv, timeout_s, output=cp.stdout, stderr=cp.stderr)
            raise VcanHarnessError(
                f"user-mode guest failed (rc={cp.returncode}): {_tail(cp.stderr, 6)}", cp)
        if cp.returncode == 125 and "vcan-init:" in cp.stderr:
            raise VcanHarnessError(f"user-mode guest init failed: {_tail(cp.stderr)}", cp)
        return cp

    # ------------------------------------------------------------- teardown
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.kind == "native" and self.created:
            subprocess.run(["ip", "link", "del", "dev", self.interface],
                           stdin=subprocess.DEVNULL, capture_output=True, timeout=10)

    def __enter__(self) -> "VcanEnvironment":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------- probing
def _native(interface: str) -> tuple[VcanEnvironment | None, str]:
    sysdir = Path("/sys/class/net") / interface
    is_root = os.geteuid() == 0
    ip = shutil.which("ip") or next((p for p in ("/usr/sbin/ip", "/sbin/ip", "/usr/bin/ip")
                                     if os.access(p, os.X_OK)), None)

    def ip_cmd(*args):
        return subprocess.run([ip, *args], stdin=subprocess.DEVNULL, capture_output=True,
                              text=True, timeout=15)

    def ip_err(cp) -> str:
        msg = (cp.stderr or cp.stdout).strip().splitlines()
        msg = msg[-1] if msg else f"exit status {cp.returncode}"
        return msg.removeprefix("Error: ").rstrip(".")

    if sysdir.exists():
        try:
            iftype = int((sysdir / "type").read_text().strip())
            flags = int((sysdir / "flags").read_text().strip(), 16)
        except (OSError, ValueError) as e:
            return None, f"cannot read {sysdir}: {e}"
        if iftype != _ARPHRD_CAN:
            return None, f"{interface} exists but is not a CAN interface (type {iftype})"
        if flags & _IFF_UP:
            return VcanEnvironment("native", interface, f"host {interface} (already up)"), ""
        if not is_root or ip is None:
            return None, f"{interface} exists but is down (not root, cannot set it up)"
        cp = ip_cmd("link", "set", "up", interface)
        if cp.returncode != 0:
            return None, f"{interface} exists but is down (ip link set up: {ip_err(cp)})"
        return VcanEnvironment("native", interface, f"host {interface} (set up by us)"), ""

    if not is_root:
        return None, f"{interface} does not exist and not root (cannot ip link add)"
    if ip is None:
        return None, "ip (iproute2) not found"
    if shutil.which("modprobe"):  # harmless where it's built in or missing
        subprocess.run(["modprobe", "-q", "vcan"], stdin=subprocess.DEVNULL,
                       capture_output=True, timeout=15)
    cp = ip_cmd("link", "add", "dev", interface, "type", "vcan")
    if cp.returncode != 0:
        return None, f"ip link add: {ip_err(cp)}"
    cp = ip_cmd("link", "set", "up", interface)
    if cp.returncode != 0:
        ip_cmd("link", "del", "dev", interface)
        return None, f"ip link set up: {ip_err(cp)}"
    env = VcanEnvironment("native", interface, f"host {interface} (created by us)", created=True)
    atexit.register(env.close)
    return env, ""


def _uml(interface: str, harness_dir: Path, cache_dir: Path) -> tuple[VcanEnvironment | None, str]:
    env = dict(os.environ, VCAN_UML_CACHE=str(cache_dir))
    setup = harness_dir / "setup-uml.sh"
    if not setup.exists():
        return None, f"{setup} missing"
    try:
        cp = _run_group(["bash", str(setup)], _env_float("EWBD_VCAN_SETUP_TIMEOUT", 600.0), env=env)
    except subprocess.TimeoutExpired as e:
        return None, f"setup-uml.sh timed out after {e.timeout:.0f} s"
    except OSError as e:
        return None, f"cannot run setup-uml.sh: {e}"
    if cp.returncode != 0:
        return None, _tail(cp.stderr or cp.stdout)
    vers = ""
    try:
        vers = " ".join((cache_dir / "versions.txt").read_text().split())
    except OSError:
        pass
    uenv = VcanEnvironment("uml", interface, f"user-mode kernel ({vers or cache_dir})",
                           cache_dir=cache_dir, harness_dir=harness_dir)
    # boot check: proves the kernel runs on this CPU and the interface comes up
    try:
        cp = uenv.run(["cat", f"/sys/class/net/{interface}/flags"], timeout_s=20)
    except subprocess.TimeoutExpired:
        return None, "boot check timed out"
    except VcanHarnessError as e:
        return None, f"boot check: {e}"
    if cp.returncode != 0:
        return None, f"boot check: {interface} missing in the guest (rc={cp.returncode}): {_tail(cp.stderr)}"
    return uenv, ""


def probe_vcan(interface: str = "vcan0", *, mode: str | None = None,
               harness_dir: str | os.PathLike | None = None,
               cache_dir: str | os.PathLike | None = None) -> tuple[VcanEnvironment | None, str]:
    """Like :func:`find_vcan` but returns ``(env, reason)``; reason is "" on success."""
    mode = (mode or os.environ.get("EWBD_VCAN_MODE") or "auto").strip().lower()
    if mode not in ("auto", "native", "uml"):
        return None, f"EWBD_VCAN_MODE={mode!r} is not one of auto, native, uml"
    hdir = Path(harness_dir) if harness_dir else HARNESS_DIR
    cdir = Path(cache_dir) if cache_dir else default_cache_dir()
    t0 = time.monotonic()
    native_reason = "not tried (EWBD_VCAN_MODE=uml)"
    if mode in ("auto", "native"):
        env, native_reason = _native(interface)
        if env is not None:
            env.setup_s = time.monotonic() - t0
            return env, ""
        if mode == "native":
            return None, f"no native vcan ({native_reason}); user-mode kernel not tried (EWBD_VCAN_MODE=native)"
    env, uml_reason = _uml(interface, hdir, cdir)
    if env is not None:
        env.setup_s = time.monotonic() - t0
        return env, ""
    return None, f"no native vcan ({native_reason}) and user-mode kernel setup failed: {uml_reason}"


def find_vcan(interface: str = "vcan0", **kwargs) -> VcanEnvironment | None:
    """Return a :class:`VcanEnvironment` for ``interface``, or None; then
    :func:`last_reason` tells why. Keyword arguments as for :func:`probe_vcan`."""
    global _last_reason
    env, _last_reason = probe_vcan(interface, **kwargs)
    return env


def last_reason() -> str:
    """Why the latest :func:`find_vcan` returned None ("" if it did not)."""
    return _last_reason


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")
