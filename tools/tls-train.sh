#!/usr/bin/env bash
# A real training run with 2 remote workers, over plaintext TCP and over QUIC + mTLS, on the
# loopback between two iceoryx2 domains (release build: cargo build --release first).
# BENCHMARKS.md "With mutual TLS" has its figures. STEPS=N and D=DIR to change them.
set -u
BIN="$(cd "$(dirname "$0")/.." && pwd)/target/release/hvacrl"
D=${D:-/tmp/hvacrl-tls-train}; rm -rf "$D/a" "$D/b" "$D/certs"; mkdir -p "$D/a" "$D/b"
printf '[dqn]\nteacher = "none"\n' > $D/c.toml
$BIN tunnel certs --out $D/certs --hosts 127.0.0.1,localhost
STEPS=${STEPS:-40000}
for mode in tcp tls; do
  PORT=$((20000 + RANDOM % 20000))
  if [ $mode = tls ]; then
    LA="--listen 127.0.0.1:$PORT --tls $D/certs/127.0.0.1"; LB="--connect 127.0.0.1:$PORT --tls $D/certs/localhost"
  else
    LA="--listen tcp/127.0.0.1:$PORT"; LB="--connect tcp/127.0.0.1:$PORT"
  fi
  start=$(date +%s)
  (cd $D/a && HVACRL_IPC_DOMAIN=tlsA-$mode-$$ RAYON_NUM_THREADS=1 $BIN --config $D/c.toml train --algos dqn --run r-$mode --steps $STEPS --workers 0 --remote-workers 2 $LA --no-eval --quiet > $D/train-$mode.out 2> $D/train-$mode.err) &
  T=$!
  sleep 2
  (cd $D/b && HVACRL_IPC_DOMAIN=tlsB-$mode-$$ RAYON_NUM_THREADS=1 $BIN --config $D/c.toml workers --run r-$mode --algo dqn --first 0 --count 2 --steps $STEPS $LB > $D/workers-$mode.out 2> $D/workers-$mode.err)
  wait $T
  echo "$mode: train rc=$? $(( $(date +%s) - start )) s"
  # The two domains were this script's own: what iceoryx2 keeps of them for their life.
  for dom in tlsA-$mode-$$ tlsB-$mode-$$; do
    rm -rf "/tmp/iceoryx2/domains/$dom"; rm -f /dev/shm/iox2_"$dom"_*
  done
  python3 - "$D/a/runs/r-$mode/dqn-s0/pipeline.json" <<'PY'
import json,sys
d=json.load(open(sys.argv[1]))['learner']
print({k:d[k] for k in ['consumed','batches','lost_batches','bad_batches','foreign_batches','elapsed_s','updates']}, 'transitions/s', round(d['consumed']/d['elapsed_s']))
for w in d['workers']: print('  worker',w['worker_id'],'transitions',w['transitions'],'bad',w['bad_batches'])
PY
done
