#!/usr/bin/env bash
# Times `bevpf console` on the built-in demo until GET /api/health answers, then stops it (SIGINT).
#   CACHE=/tmp/fresh_cache bash tools/console_start_time.sh   # first start: generates the demo world
#   CACHE=/tmp/fresh_cache bash tools/console_start_time.sh   # again: a later start (world cached)
# CACHE defaults to ~/.cache/bevpf; PORT to 18123. Run from the repository root after `make setup`.
set -u
export BEVPF_CACHE=${CACHE:-$HOME/.cache/bevpf}
port=${PORT:-18123}
log=$(mktemp)
t0=$(date +%s.%N)
.venv/bin/bevpf console --port "$port" --no-journal >"$log" 2>&1 &
pid=$!
for _ in $(seq 1 1200); do
  if curl -sf "http://127.0.0.1:$port/api/health" >/dev/null; then
    echo "console answered /api/health after $(echo "$(date +%s.%N) - $t0" | bc) s (load: $(cut -d' ' -f1-3 /proc/loadavg))"
    break
  fi
  if ! kill -0 "$pid" 2>/dev/null; then echo "the console exited; its output:"; cat "$log"; exit 1; fi
  sleep 0.5
done
kill -INT "$pid"; wait "$pid"; rm -f "$log"
