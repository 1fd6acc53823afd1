#!/bin/bash
# The figures of bench/README.md and bench/RESULTS.md, one run each, in this order.
cd "$(dirname "$0")/.."
date
./target/release/lsogp-bench report > /tmp/report.log 2>&1
date
./target/release/lsogp-bench scaling --refit-budget-s 20 --out bench/results/scaling-1e6 > /tmp/scaling.log 2>&1
date
./target/release/lsogp-service --name pybench --preset arm --wait spin > /dev/null 2>&1 &
SP=$!
sleep 0.5
target/pyenv/bin/python client/python/bench_predict.py --service pybench > bench/results/python-predict-spin.json 2>&1
kill -TERM $SP; wait $SP
# The Rust client under the same conditions (its own spin service, idle, back to back and 1 kHz).
./target/release/lsogp-bench latency --wait spin --rates 0,1000 --calls 5000 --out bench/results/latency-rust-vs-python > bench/results/latency-rust-vs-python.md 2>&1
date
