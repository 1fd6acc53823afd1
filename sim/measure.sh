#!/bin/bash
# One run each; the service is the real lsogp-service binary.
set -u
cd "$(dirname "$0")/.."
R=sim/results
S=./target/release/lsogp-service
X=./target/release/lsogp-sim
svc() { $S --name "$1" --preset "$2" --wait "$3" >/dev/null 2>"$R/$1.log" & echo $! ; }
stop() { kill -TERM "$1"; wait "$1" 2>/dev/null; }
date
# 1. mecanum at 100 Hz over 20 seeds (event, the service default)
p=$(svc m100 mecanum event); sleep 0.5
$X stream mecanum --service m100 --rate-hz 100 --seeds 20 --out $R/mecanum-100hz-seeds --no-plots > $R/mecanum-100hz-seeds.md 2>$R/mecanum-100hz-seeds.err
stop $p
# 2. machine floor: the scheduler alone for 60 s at 1 kHz
$X timer --rate-hz 1000 --duration 60 > $R/timer-1khz-60s.json 2>$R/timer-1khz-60s.err
# 3. 1 kHz for 60 s, arm and mecanum, spin and event
for w in spin event; do for plant in arm mecanum; do
  p=$(svc k-$plant-$w $plant $w); sleep 0.5
  $X stream $plant --service k-$plant-$w --rate-hz 1000 --duration 60 --reset --out $R/$plant-1khz-60s-$w > /dev/null 2>$R/$plant-1khz-60s-$w.err
  stop $p
done; done
date
