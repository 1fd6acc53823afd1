"""Helpers for tests that run a real ``lsogp-service`` (the client's own tests and the MuJoCo
example's): unique service names, and a service child process that is always stopped and
reaped (SIGTERM, then SIGKILL after a bounded wait).

The service binary is ``$LSOGP_SERVICE`` or, by default, ``target/debug/lsogp-service`` of
the checkout the caller names.
"""

import json
import os
import signal
import subprocess
import time
from pathlib import Path


def service_binary(checkout: Path) -> str:
    """``$LSOGP_SERVICE``, else ``target/debug/lsogp-service`` under ``checkout``."""
    return os.environ.get("LSOGP_SERVICE", str(checkout / "target" / "debug" / "lsogp-service"))


def unique(tag: str, prefix: str = "pytest") -> str:
    """A service name no other test or test run uses."""
    return f"{prefix}-{os.getpid()}-{time.monotonic_ns()}-{tag}"


class ServiceProcess:
    """An ``lsogp-service`` child under ``name``; stop it with :meth:`stop` (in a ``finally``)."""

    def __init__(self, binary, name, wait="event", preset="arm", extra=()):
        self.binary = binary
        self.name = name
        self.proc = subprocess.Popen(
            [binary, "--name", name, "--preset", preset, "--wait", wait, *extra],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    def ctl(self, *args):
        """``lsogp-service ctl --name NAME ARGS…``, its JSON output parsed."""
        out = subprocess.run(
            [self.binary, "ctl", "--name", self.name, "--timeout-ms", "5000", *args],
            capture_output=True,
            text=True,
            timeout=30,
        )
        if out.returncode != 0:
            raise RuntimeError(out.stderr)
        return json.loads(out.stdout)

    def kill(self):
        """SIGKILL and reap."""
        self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self):
        """SIGTERM, up to 10 s to exit, then SIGKILL; always reaped."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill()
