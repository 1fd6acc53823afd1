"""The MuJoCo example as a test: a short run reaches its goals through a real lsogp-service,
and bad use ends with a clear error (wrong model, no service, service killed mid-run).
The service binary is $LSOGP_SERVICE, or target/debug/lsogp-service of this checkout."""

import os
import signal
import subprocess
import sys
import tempfile
import time
import unittest
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SERVICE = os.environ.get("LSOGP_SERVICE", str(ROOT / "target" / "debug" / "lsogp-service"))
sys.path.insert(0, str(HERE))

import reach  # noqa: E402


def unique(tag):
    return f"mjtest-{os.getpid()}-{time.monotonic_ns()}-{tag}"


class Service:
    def __init__(self, name, preset="arm"):
        self.proc = subprocess.Popen(
            [SERVICE, "--name", name, "--preset", preset],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Reach(unittest.TestCase):
    def test_short_run_reaches_its_goals_and_writes_a_plot(self):
        name = unique("ok")
        svc = Service(name)
        try:
            with tempfile.TemporaryDirectory() as d:
                png = os.path.join(d, "reach.png")
                code = reach.main(["--service", name, "--goals", "2", "--plot", png])
                self.assertEqual(code, 0)
                self.assertGreater(os.path.getsize(png), 1000)
        finally:
            svc.stop()

    def test_wrong_model_is_a_dimension_error(self):
        name = unique("mecanum")
        svc = Service(name, preset="mecanum")
        try:
            args = reach.parse(["--service", name, "--goals", "1", "--plot", ""])
            with self.assertRaises(reach.lsogp_client.LsogpDimensionError):
                reach.reach(args)
        finally:
            svc.stop()

    def test_no_service(self):
        args = reach.parse(["--service", unique("none"), "--timeout", "0.2", "--plot", ""])
        with self.assertRaises(reach.lsogp_client.LsogpServiceNotFound):
            reach.reach(args)

    def test_service_killed_mid_run_ends_with_a_timeout_error(self):
        name = unique("killed")
        svc = Service(name)
        try:
            run = subprocess.Popen(
                [sys.executable, str(HERE / "reach.py"), "--service", name, "--goals", "1000",
                 "--timeout", "0.5", "--plot", ""],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            # Let it get going (it prints a line per goal), then kill the learner.
            time.sleep(1.5)
            svc.proc.kill()
            svc.proc.wait(timeout=10)
            try:
                out, err = run.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                run.kill()
                run.communicate()
                self.fail("reach.py hung after the service was killed")
            self.assertEqual(run.returncode, 2, out + err)
            self.assertIn("no answer from the service", err)
        finally:
            svc.stop()


if __name__ == "__main__":
    unittest.main()
