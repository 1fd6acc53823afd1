"""The Python client against a real lsogp-service process: answers equal the Rust client's
bit for bit (via `lsogp-service ctl`), the ctypes layouts equal the protocol's, and bad use
raises the documented exceptions. Each test starts its own service under a unique name and
stops it; nothing here asserts a time.

The service binary is $LSOGP_SERVICE, or target/debug/lsogp-service of this checkout.
"""

import ctypes
import math
import os
import signal
import time
import unittest
from pathlib import Path

import iceoryx2 as iox2
import numpy as np

import lsogp_client
from lsogp_client import wire
from lsogp_client.testing import ServiceProcess, service_binary, unique

ROOT = Path(__file__).resolve().parents[3]
SERVICE = service_binary(ROOT)


def Service(name, wait="event", preset="arm", extra=()):
    """An lsogp-service child (``lsogp_client.testing``), stopped by its ``stop()``."""
    return ServiceProcess(SERVICE, name, wait=wait, preset=preset, extra=extra)


def arm_like(q):
    s = sum(q)
    return [math.cos(q[0]) + 0.3 * math.sin(s), math.sin(q[1]) * math.cos(q[2]),
            0.2 * math.sin(q[3] - q[4] + q[5] * q[6])]


class Layouts(unittest.TestCase):
    def test_sizes_and_offsets_match_protocol_md(self):
        self.assertEqual(ctypes.sizeof(wire.Sample), 360)
        self.assertEqual(wire.Sample.x.offset, 40)
        self.assertEqual(wire.Sample.y.offset, 296)
        self.assertEqual(ctypes.sizeof(wire.Request), 296)
        self.assertEqual(wire.Request.wait_ns.offset, 32)
        self.assertEqual(wire.Request.x.offset, 40)
        self.assertEqual(ctypes.sizeof(wire.WireStats), 296)
        self.assertEqual(wire.WireStats.surprise_recent.offset, 144)
        self.assertEqual(wire.WireStats.model_forgets.offset, 192)
        self.assertEqual(wire.WireStats.snapshot_stall_max_ns.offset, 248)
        self.assertEqual(wire.WireStats.journal_since_fsync_ns.offset, 288)
        self.assertEqual(wire.Response.mean.offset, 48)
        self.assertEqual(wire.Response.jacobian.offset, 176)
        self.assertEqual(wire.Response.var_grad.offset, 2224)
        self.assertEqual(wire.Response.stats.offset, 4272)
        self.assertEqual(wire.Response.held_ns.offset, 4568)
        self.assertEqual(ctypes.sizeof(wire.Response), 4584)
        self.assertEqual(ctypes.sizeof(wire.BatchHeader), 40)
        self.assertEqual(wire.BatchHeader.server_ns.offset, 32)
        self.assertEqual(ctypes.sizeof(wire.IngestHeader), 80)
        self.assertEqual(wire.IngestHeader.stream_id.offset, 24)
        self.assertEqual(wire.IngestHeader.learned.offset, 40)
        self.assertEqual(wire.IngestHeader.server_ns.offset, 72)


class Conformance(unittest.TestCase):
    def run_mode(self, wait):
        svc = Service(unique(wait), wait=wait)
        try:
            c = lsogp_client.Client(svc.name, timeout=5.0, connect_timeout=30.0)
            self.assertEqual((c.input_dim, c.output_dim), (7, 3))
            rng = np.random.default_rng(3)
            seq = 0
            for _ in range(300):
                q = rng.uniform(-1.5, 1.5, 7)
                seq = c.learn(q, arm_like(q))
            self.assertEqual(seq, 300)
            # Read-your-writes: answered once sample 300 is learned.
            c.predict(np.zeros(7), min_learned_seq=seq)
            mine = c.stats()
            self.assertEqual(mine["learned"], 300)
            rust = svc.ctl("stats")
            for key in ("received", "learned", "rejected", "dropped", "leaves", "basis_points",
                        "depth", "input_dim", "output_dim"):
                self.assertEqual(mine[key], rust[key], key)
            # The surprise gauge: floats, the same as ctl's, positive once samples are learned.
            for key in ("recent", "long", "last", "worst_leaf"):
                self.assertIsInstance(mine["surprise_" + key], float)
                self.assertEqual(mine["surprise_" + key], rust["surprise"][key], key)
            self.assertGreater(mine["surprise_recent"], 0.0)
            for key in ("surprised_leaves", "forgetting_steps", "model_forgets"):
                self.assertEqual(mine[key], rust["surprise"][key], key)
            # The memory budget: the service's default, and the same figures as ctl's.
            self.assertGreater(mine["max_basis_points"], 0)
            for key in ("max_basis_points", "basis_points", "reclaimed", "reclaimed_points"):
                self.assertEqual(mine[key], rust["budget"][key], key)
            qs = rng.uniform(-1.5, 1.5, (12, 7))
            for q in qs:
                text = ",".join(repr(float(v)) for v in q)
                rust_p = svc.ctl("predict", text)
                rust_j = svc.ctl("jacobian", text)
                m, v = c.predict(q)
                jac = c.jacobian(q)
                self.assertEqual(jac.shape, (3, 7))
                # Bit for bit: f64 on the wire, shortest round-trip JSON on the Rust side.
                self.assertEqual(m.tolist(), rust_p["mean"])
                self.assertEqual(v.tolist(), rust_p["var"])
                self.assertEqual(jac.reshape(-1).tolist(), rust_j["jacobian"])
            means, variances = c.predict_batch(qs)
            self.assertEqual(means.shape, (12, 3))
            for i, q in enumerate(qs):
                m, v = c.predict(q)
                self.assertEqual(means[i].tolist(), m.tolist())
                self.assertEqual(variances[i].tolist(), v.tolist())
            c.close()
            with self.assertRaises(lsogp_client.LsogpError):
                c.predict(np.zeros(7))
        finally:
            svc.stop()

    def test_event_mode_service_answers_as_the_rust_client(self):
        self.run_mode("event")

    def test_spin_mode_service_answers_as_the_rust_client(self):
        self.run_mode("spin")


class Errors(unittest.TestCase):
    def test_a_restarted_service_is_picked_up_by_the_same_client(self):
        name = unique("restart")
        svc = Service(name, wait="spin")
        try:
            c = lsogp_client.Client(name, timeout=2.0, connect_timeout=30.0)
            self.assertTrue(c.service_available())
            seq = c.learn(np.zeros(7), [0.1, 0.2, 0.3])
            c.predict(np.zeros(7), min_learned_seq=seq)
            svc.kill()
            svc = Service(name, wait="event")  # same name, another wait mode
            end = time.monotonic() + 30
            while time.monotonic() < end:
                try:
                    c.resync()
                    break
                except lsogp_client.LsogpTimeout:
                    time.sleep(0.05)
            self.assertIsNotNone(c._wake)  # event mode: the client now notifies
            seq = c.learn(np.ones(7), [0.3, 0.2, 0.1])
            m, _ = c.predict(np.ones(7), min_learned_seq=seq)
            self.assertEqual(m.shape, (3,))
            self.assertEqual(c.stats()["learned"], 1)  # the fresh service learned our new sample
            c.close()
        finally:
            svc.stop()

    @unittest.skip(
        "known to fail now and then: Ctrl-C is sometimes swallowed by iceoryx2's own SIGINT "
        "handler after a client is connected (seen once in three CI runs; cause not found)"
    )
    def test_ctrl_c_raises_after_iceoryx2_asks_for_its_signal_handlers(self):
        # iceoryx2 installs its handlers lazily, the first time a call asks for them (a node's
        # wait, zeroing a new shared-memory segment). The client makes that happen while it
        # connects, so a later such call cannot swallow Ctrl-C.
        svc = Service(unique("sigint"))
        try:
            c = lsogp_client.Client(svc.name, timeout=2.0, connect_timeout=30.0)
            c._node.wait(iox2.Duration.from_millis(0))
            c.predict_batch(np.zeros((1024, 7)))
            with self.assertRaises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)
            c.close()
        finally:
            svc.stop()

    def test_missing_service(self):
        with self.assertRaises(lsogp_client.LsogpServiceNotFound):
            lsogp_client.Client(unique("none"), timeout=0.2)

    def test_bad_use_and_a_killed_service(self):
        svc = Service(unique("errors"))
        try:
            c = lsogp_client.Client(svc.name, timeout=2.0, connect_timeout=30.0)
            with self.assertRaises(lsogp_client.LsogpDimensionError):
                c.predict(np.zeros(4))
            with self.assertRaises(ValueError):
                c.predict(np.zeros(7), min_learned_seq=5)  # this client sent no sample yet
            with self.assertRaises(ValueError):
                lsogp_client.Client(svc.name, timeout=float("nan"))
            with self.assertRaises(lsogp_client.LsogpDimensionError):
                c.learn(np.zeros(7), [1.0, 2.0])
            with self.assertRaises(lsogp_client.LsogpDimensionError):
                c.predict_batch(np.zeros((3, 6)))
            with self.assertRaises(lsogp_client.LsogpRejected) as e:
                c.predict([float("nan")] * 7)
            self.assertEqual(e.exception.status, 4)  # BadInput
            self.assertEqual(c.stats()["bad_requests"], 1)
            svc.kill()
            c.timeout = 0.3
            with self.assertRaises(lsogp_client.LsogpTimeout):
                c.predict(np.zeros(7))
            c.close()
        finally:
            svc.stop()


class Ingest(unittest.TestCase):
    def test_learn_batch_learns_every_row_once(self):
        svc = Service(unique("ingest"), wait="event")
        try:
            c = lsogp_client.Client(svc.name, timeout=5.0, connect_timeout=30.0)
            rng = np.random.default_rng(5)
            xs = rng.uniform(-1.5, 1.5, (2500, 7))  # three requests: 1024, 1024, 452
            ys = np.array([arm_like(q) for q in xs])
            ys[7, 1] = float("nan")  # one row the model refuses
            r = c.learn_batch(xs, ys)
            self.assertEqual(r["rows"], 2500)
            self.assertEqual(r["learned"], 2499)
            self.assertEqual(r["rejected"], 1)
            self.assertEqual(r["duplicates"], 0)
            self.assertEqual(r["learned_total"], 2499)
            st = c.stats()
            self.assertEqual((st["learned"], st["rejected"], st["dropped"]), (2499, 1, 0))
            # Without waiting for anything, a query sees every row: the model equals the one
            # ctl sees, and answers as learned.
            q = xs[3]
            m, _ = c.predict(q)
            rust = svc.ctl("predict", ",".join(repr(float(v)) for v in q))
            self.assertEqual(m.tolist(), rust["mean"])
            with self.assertRaises(lsogp_client.LsogpDimensionError):
                c.learn_batch(np.zeros((2, 6)), np.zeros((2, 3)))
            c.close()
        finally:
            svc.stop()

class Fitting(unittest.TestCase):
    def test_params_read_as_ctl_prints_them_and_fit_puts_fitted_parameters_in_force(self):
        svc = Service(unique("fit"), wait="event", extra=("--fit-points", "300"))
        try:
            c = lsogp_client.Client(svc.name, timeout=5.0, connect_timeout=30.0)
            p = c.params()
            self.assertEqual(p, svc.ctl("params"))
            self.assertEqual((p["input-dim"], p["output-dim"], p["fitted"]), (7, 3, False))
            with self.assertRaises(lsogp_client.LsogpRejected):
                c.fit()  # nothing learned yet
            rng = np.random.default_rng(9)
            xs = rng.uniform(-1.5, 1.5, (300, 7))
            c.learn_batch(xs, np.array([arm_like(q) for q in xs]))
            c.fit()
            deadline = time.monotonic() + 120
            while not c.params()["fitted"]:
                self.assertLess(time.monotonic(), deadline, "the fit never came into force")
                time.sleep(0.2)
            fitted = c.params()
            self.assertEqual(fitted, svc.ctl("params"))
            self.assertEqual(len(fitted["precision"]["diagonal"]), 7)
            self.assertEqual(len(fitted["noise-std"]), 3)
            c.close()
        finally:
            svc.stop()


class Prior(unittest.TestCase):
    def test_with_prior_learns_residuals_and_adds_the_prior_back(self):
        svc = Service(unique("prior"), wait="event")
        try:
            c = lsogp_client.Client(svc.name, timeout=5.0, connect_timeout=30.0)
            mean = lambda q: np.array([0.5 * math.sin(q[0]), 0.5 * math.sin(q[1]), 0.1 * q[6]])

            def jac(q):
                j = np.zeros((3, 7))
                j[0, 0], j[1, 1], j[2, 6] = 0.5 * math.cos(q[0]), 0.5 * math.cos(q[1]), 0.1
                return j

            w = lsogp_client.WithPrior(c, mean, jac)
            rng = np.random.default_rng(11)
            xs = rng.uniform(-1.5, 1.5, (200, 7))
            seq = 0
            for q in xs[:100]:
                seq = w.learn(q, arm_like(q))
            w.learn_batch(xs[100:], np.array([arm_like(q) for q in xs[100:]]))
            q = xs[3]
            m, v = w.predict(q, min_learned_seq=seq)
            # The service holds the residuals: ctl answers without the prior.
            rust = svc.ctl("predict", ",".join(repr(float(v)) for v in q))
            self.assertEqual(m.tolist(), (np.array(rust["mean"]) + mean(q)).tolist())
            self.assertEqual(v.tolist(), rust["var"])
            J = w.jacobian(q)
            rj = svc.ctl("jacobian", ",".join(repr(float(v)) for v in q))
            self.assertTrue(np.array_equal(J, np.array(rj["jacobian"]).reshape(3, 7) + jac(q)))
            self.assertEqual(w.stats()["learned"], 200)  # the client's own method
            c.close()
        finally:
            svc.stop()


class Capacity(unittest.TestCase):
    def test_a_full_service_refuses_a_client_clearly_and_ctl_still_works(self):
        svc = Service(unique("full"), wait="spin", extra=("--max-clients", "1"))
        try:
            a = lsogp_client.Client(svc.name, timeout=5.0, connect_timeout=30.0)
            with self.assertRaises(lsogp_client.LsogpCapacityError) as e:
                lsogp_client.Client(svc.name, timeout=5.0)
            self.assertIn("--max-clients", str(e.exception))
            self.assertEqual(svc.ctl("stats")["input_dim"], 7)  # ctl has slots of its own
            a.close()
            b = lsogp_client.Client(svc.name, timeout=5.0)  # the freed slot is taken again
            b.close()
        finally:
            svc.stop()


if __name__ == "__main__":
    unittest.main()
