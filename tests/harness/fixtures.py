"""pytest fixtures for tests that need a SocketCAN vcan.

Enable in tests/conftest.py with:   pytest_plugins = ["tests.harness.fixtures"]

``vcan_env`` (session scope) is a :class:`tests.harness.vcan.VcanEnvironment` for
vcan0: the host's own vcan where there is one, else a User-Mode-Linux guest per run.
It skips (with the exact reason) only when no vcan can be obtained at all; with
CI=true in the environment it fails instead, so that CI never passes an end-to-end
test silently skipped. Its speed (``vcan_env.speed``, tests/harness/speed.py) is measured once,
here: the guest tests take their rates and timeouts from it.
"""

from __future__ import annotations

import subprocess

import pytest

from tests.harness.vcan import VcanEnvironment, VcanHarnessError, find_vcan, in_ci, last_reason


def unavailable(reason: str, ci: bool | None = None) -> None:
    """Skip outside CI, fail in CI (pytest outcome exceptions)."""
    if in_ci() if ci is None else ci:
        pytest.fail(f"vcan required in CI (CI=true): {reason}", pytrace=False)
    pytest.skip(f"no vcan: {reason}")


@pytest.fixture(scope="session")
def vcan_env() -> VcanEnvironment:
    env = find_vcan("vcan0")
    if env is None:
        unavailable(last_reason())
    print(f"\n[vcan] {env.kind}: {env.description}; obtained in {env.setup_s:.2f} s")
    try:  # measured once for the session: every guest test's rate and timeouts come from it
        print(f"[vcan] {env.speed.describe()}")
    except (VcanHarnessError, subprocess.TimeoutExpired) as exc:
        env.close()  # the vcan is there: a probe that fails (a slow host included) is a failure, not a skip
        pytest.fail(f"the speed probe in the guest failed: {exc}", pytrace=False)
    try:
        yield env
    finally:
        env.close()


@pytest.fixture(scope="session")
def systemd_guest():
    """A :class:`tests.harness.systemd.SystemdGuest` (kernel fetched, venv built): skipped with
    the reason when the host cannot have one, a failure instead with CI=true."""
    from tests.harness.systemd import find_systemd_guest
    guest, reason = find_systemd_guest()
    if guest is None:
        unavailable(f"systemd guest: {reason}")
    print(f"\n[systemd] harness ready in {guest.setup_s:.2f} s (venv {guest.venv})")
    return guest
