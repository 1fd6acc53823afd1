"""The MuJoCo example as a test: a short run reaches its goals through a real lsogp-service,
and bad use ends with a clear error (wrong model, no service, service killed mid-run).
The service binary is $LSOGP_SERVICE, or target/debug/lsogp-service of this checkout."""

import contextlib
import io
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
import unittest
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))

import reach  # noqa: E402
from lsogp_client import testing  # noqa: E402

SERVICE = testing.service_binary(ROOT)


def unique(tag):
    return testing.unique(tag, prefix="mjtest")


def Service(name, preset="arm"):
    """An lsogp-service child (``lsogp_client.testing``), stopped by its ``stop()``."""
    return testing.ServiceProcess(SERVICE, name, preset=preset)


class Reach(unittest.TestCase):
    def test_short_run_reaches_its_goals_and_writes_a_plot(self):
        name = unique("ok")
        svc = Service(name)
        try:
            with tempfile.TemporaryDirectory() as d:
                png = os.path.join(d, "reach.png")
                out = io.StringIO()
                with contextlib.redirect_stdout(out):
                    code = reach.main(["--service", name, "--goals", "2", "--plot", png])
                self.assertEqual(code, 0, out.getvalue())
                self.assertGreater(os.path.getsize(png), 1000)
                lines = out.getvalue().splitlines()
                for g in (0, 1):
                    line = next(l for l in lines if l.startswith(f"goal {g}:"))
                    self.assertIn("reached in", line)
                    self.assertNotIn("NOT", line)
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
        args = reach.parse(["--service", unique("none"), "--connect-timeout", "0.2", "--plot", ""])
        with self.assertRaises(reach.lsogp_client.LsogpServiceNotFound):
            reach.reach(args)

    def _start_long_run(self, name):
        run = subprocess.Popen(
            [sys.executable, str(HERE / "reach.py"), "--service", name, "--goals", "1000",
             "--timeout", "0.5", "--plot", ""],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        # Wait (at most 60 s) until the first goal is done: the loop is under way.
        end = time.monotonic() + 60
        while time.monotonic() < end:
            ready, _, _ = select.select([run.stdout], [], [], 1.0)
            if ready and run.stdout.readline().startswith("goal 0:"):
                return run
            if run.poll() is not None:
                break
        run.kill()
        run.communicate()
        self.fail("reach.py did not get through its first goal")

    def _finish(self, run):
        try:
            return run.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            run.kill()
            run.communicate()
            self.fail("reach.py hung")

    def test_service_killed_mid_run_ends_with_a_timeout_error(self):
        name = unique("killed")
        svc = Service(name)
        try:
            run = self._start_long_run(name)
            svc.proc.kill()
            svc.proc.wait(timeout=10)
            out, err = self._finish(run)
            self.assertEqual(run.returncode, 2, out + err)
            self.assertIn("no answer from the service", err)
        finally:
            svc.stop()

    def test_ctrl_c_stops_the_run(self):
        name = unique("sigint")
        svc = Service(name)
        try:
            run = self._start_long_run(name)
            run.send_signal(signal.SIGINT)
            out, err = self._finish(run)
            self.assertEqual(run.returncode, 130, out + err)
            self.assertIn("interrupted", err)
        finally:
            svc.stop()


if __name__ == "__main__":
    unittest.main()
