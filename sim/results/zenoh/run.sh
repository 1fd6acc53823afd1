#!/usr/bin/env bash
# The closed-loop and fleet measurements over Zenoh of sim/README.md ("Over Zenoh"), with
# their IPC counterparts, one after the other on loopback. Needs the release build with the
# feature: cargo build --release -p lsogp-sim --features zenoh
set -euo pipefail
cd "$(dirname "$0")/../../.."
sim=target/release/lsogp-sim
out=sim/results/zenoh
port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

serve() { # NAME PLANT WAIT PORT -> pid in $svc
    $sim serve --name "$1" --plant "$2" --wait "$3" --zenoh-listen "tcp/127.0.0.1:$4" 2>"$out/$1.log" &
    svc=$!
    sleep 1
}
stop() { kill -TERM "$svc"; wait "$svc" || true; }

# 1. Mecanum at 100 Hz, 20 seeds, event-mode service: over Zenoh, then over IPC.
p=$(port); serve zm-$$ mecanum event "$p"
$sim stream mecanum --service zm-$$ --transport zenoh --connect "tcp/127.0.0.1:$p" --rate-hz 100 --seeds 20 --no-plots --out $out/mecanum-100hz-zenoh | tee $out/mecanum-100hz-zenoh.md
$sim stream mecanum --service zm-$$ --rate-hz 100 --seeds 20 --no-plots --out $out/mecanum-100hz-ipc | tee $out/mecanum-100hz-ipc.md
stop

# 2. The arm at 1 kHz, spin-mode service: 20 seeds to the goal, then 30 s with new goals.
p=$(port); serve za-$$ arm spin "$p"
$sim stream arm --service za-$$ --transport zenoh --connect "tcp/127.0.0.1:$p" --rate-hz 1000 --seeds 20 --no-plots --out $out/arm-1khz-zenoh | tee $out/arm-1khz-zenoh.md
$sim stream arm --service za-$$ --rate-hz 1000 --seeds 20 --no-plots --out $out/arm-1khz-ipc | tee $out/arm-1khz-ipc.md
$sim stream arm --service za-$$ --transport zenoh --connect "tcp/127.0.0.1:$p" --rate-hz 1000 --duration 30 --reset --no-plots --out $out/arm-1khz-30s-zenoh > $out/arm-1khz-30s-zenoh.json
$sim stream arm --service za-$$ --rate-hz 1000 --duration 30 --reset --no-plots --out $out/arm-1khz-30s-ipc > $out/arm-1khz-30s-ipc.json
stop

# 3. Fleets of 4, 20 runs, shared against separate models, both plants, both transports.
for t in ipc zenoh; do
    for plant in mecanum arm; do
        $sim fleet $plant --robots 4 --spawn --transport $t --models both --runs 20 --no-plots --out $out/fleet-$plant-$t | tee $out/fleet-$plant-$t.md
    done
done
