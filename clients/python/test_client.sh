#!/usr/bin/env bash
# The Python client test: starts `flowdepth serve` on a free loopback port, runs
# clients/python/test_client.py against it (gRPC and REST), stops the server with SIGTERM
# and checks it exits 0. Needs scripts/setup (the .venv with grpcio-tools and requests, and
# the generated stubs in clients/python/gen/).
# Environment: FLOWDEPTH_BIN (default: the debug build, built here if needed).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
python="$root/.venv/bin/python"
bin="${FLOWDEPTH_BIN:-}"
if [ -z "$bin" ]; then
    cargo build --locked --quiet --bin flowdepth
    bin="${CARGO_TARGET_DIR:-$root/target}/debug/flowdepth"
fi
log="$(mktemp)"
out="$(mktemp)"
"$bin" serve --listen 127.0.0.1:0 --workers 2 --flow-preset fast --fusion classical >"$out" 2>"$log" &
pid=$!
cleanup() { kill "$pid" 2>/dev/null || true; rm -f "$log" "$out"; }
trap cleanup EXIT
for _ in $(seq 1 600); do
    grep -q '^listening ' "$out" && break
    kill -0 "$pid" 2>/dev/null || { cat "$log" >&2; echo "test_client: flowdepth serve exited" >&2; exit 1; }
    sleep 0.1
done
rest_url="$(sed -n 's/^listening rest=\([^ ]*\).*/\1/p' "$out")"
grpc_url="$(sed -n 's/.* grpc=http:\/\/\([^ ]*\).*/\1/p' "$out")"
for _ in $(seq 1 600); do
    "$python" -c "import requests,sys; sys.exit(requests.get('$rest_url/readyz', timeout=2).status_code != 200)" 2>/dev/null && break
    sleep 0.1
done
status=0
(cd clients/python && "$python" test_client.py "$rest_url" "$grpc_url") || status=$?
kill -TERM "$pid"
wait "$pid" || { echo "test_client: flowdepth serve exited $? after SIGTERM" >&2; exit 1; }
trap - EXIT
rm -f "$log" "$out"
exit "$status"
