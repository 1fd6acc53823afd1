#!/usr/bin/env bash
# Mecanum at 100 Hz, 20 seeds, over Zenoh and over IPC against one event-mode service, after
# Zenoh's threads wake the service's WaitSet (sim/README.md "Results over Zenoh"). Needs:
# cargo build --release -p lsogp-sim --features zenoh
set -euo pipefail
cd "$(dirname "$0")/../../.."
sim=target/release/lsogp-sim
out=sim/results/zenoh
p=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
$sim serve --name zw-$$ --plant mecanum --wait event --zenoh-listen "tcp/127.0.0.1:$p" 2>"$out/zw.log" &
svc=$!
sleep 1
$sim stream mecanum --service zw-$$ --transport zenoh --connect "tcp/127.0.0.1:$p" --rate-hz 100 --seeds 20 --no-plots --out $out/mecanum-100hz-zenoh-woken | tee $out/mecanum-100hz-zenoh-woken.md
$sim stream mecanum --service zw-$$ --rate-hz 100 --seeds 20 --no-plots --out $out/mecanum-100hz-ipc-woken | tee $out/mecanum-100hz-ipc-woken.md
kill -TERM $svc; wait $svc || true
# batch.json has every seed's summary; the per-seed folders are left out for size.
rm -rf $out/mecanum-100hz-*-woken/seed-*
