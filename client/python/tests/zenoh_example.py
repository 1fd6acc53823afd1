"""The README's Zenoh example (client/python/README.md, "Over Zenoh, from another host") run
as written against a real lsogp-service built with the feature `zenoh`: its endpoint and
service name are rewritten to this test's, the samples it predicts from are sent over Zenoh
too, and the printed mean must equal `lsogp-service ctl predict` bit for bit.

Not collected by `unittest discover` (it needs the `eclipse-zenoh` package and the feature
build); `.ci/run` runs it explicitly in its Zenoh section.
"""

import contextlib
import ctypes
import io
import math
import re
import socket
import time
import unittest
from pathlib import Path

import zenoh

from lsogp_client import wire
from lsogp_client.testing import ServiceProcess, service_binary, unique

ROOT = Path(__file__).resolve().parents[3]
README = ROOT / "client" / "python" / "README.md"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def readme_example():
    text = README.read_text()
    section = text[text.index("## Over Zenoh, from another host"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


class ZenohExample(unittest.TestCase):
    def test_the_readme_example_predicts_what_ctl_predicts(self):
        port = free_port()
        name = unique("zpy")
        svc = ServiceProcess(service_binary(ROOT), name, wait="spin",
                             extra=("--zenoh-listen", f"tcp/127.0.0.1:{port}"))
        try:
            endpoint = f"tcp/127.0.0.1:{port}"
            conf = zenoh.Config.from_json5(
                '{mode: "peer", connect: {endpoints: ["%s"]}, listen: {endpoints: []}, '
                'scouting: {multicast: {enabled: false}}}' % endpoint)
            with zenoh.open(conf) as session:
                # The service's queryable may take a moment to be reachable.
                deadline = time.monotonic() + 30
                stats = wire.Request(version=wire.PROTOCOL_VERSION, kind=wire.KIND_STATS)
                while not [r for r in session.get(f"lsogp/{name}/query",
                                                  payload=bytes(stats), timeout=0.5) if r.ok]:
                    self.assertLess(time.monotonic(), deadline, "no service over Zenoh")
                    time.sleep(0.1)
                # 200 samples over Zenoh, then a query that waits for the last one.
                sample = wire.Sample(version=wire.PROTOCOL_VERSION, dx=7, dy=3, stream_id=77)
                for i in range(200):
                    q = [math.sin(0.1 * i + d) for d in range(7)]
                    sample.seq = i + 1
                    sample.x[:7] = q
                    sample.y[:3] = [math.cos(q[0]), q[1] * q[2], math.sin(q[3])]
                    session.put(f"lsogp/{name}/samples", bytes(sample),
                                congestion_control=zenoh.CongestionControl.BLOCK)
                req = wire.Request(version=wire.PROTOCOL_VERSION, kind=wire.KIND_PREDICT, dx=7,
                                   stream_id=77, min_learned_seq=200, wait_ns=10_000_000_000)
                replies = [r for r in session.get(f"lsogp/{name}/query", payload=bytes(req),
                                                  timeout=15.0)]
                resp = wire.Response.from_buffer_copy(replies[0].ok.payload.to_bytes())
                self.assertEqual(resp.status, 0)
                self.assertEqual(resp.learned_total, 200)
            code = readme_example().replace("tcp/127.0.0.1:7447", endpoint)
            code = code.replace("lsogp/robot/", f"lsogp/{name}/")
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                exec(compile(code, "README example", "exec"), {})
            status, mean = out.getvalue().strip().split(" ", 1)
            self.assertEqual(status, "0")
            rust = svc.ctl("predict", "0.1,0.2,0.3,-0.4,0.5,0.6,0.7")
            # Python's repr of a float is the shortest round trip, as the Rust side's JSON.
            self.assertEqual(mean, repr(rust["mean"]))
            self.assertEqual(ctypes.sizeof(wire.Request), 296)
        finally:
            svc.stop()


if __name__ == "__main__":
    unittest.main()
