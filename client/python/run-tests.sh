#!/usr/bin/env bash
# Builds the server, starts it on free loopback ports with a temporary data dir, generates the
# Python stubs from proto/ and runs the Python tests against it.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
venv="${LAVIRA_PY_VENV:-$root/target/py-venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$here/requirements.txt"
"$venv/bin/python" "$here/generate.py"

cargo build -q -p lavira-server --bin lavira-server
bin="$root/target/debug/lavira-server"
data=$(mktemp -d)
port() { "$venv/bin/python" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1]); s.close()'; }
grpc_port=$(port); http_port=$(port)
"$bin" --grpc-addr "127.0.0.1:$grpc_port" --http-addr "127.0.0.1:$http_port" --data-dir "$data" \
  >"$data/server.log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true; rm -rf "$data"' EXIT
for _ in $(seq 1 100); do
  if curl -fsS "http://127.0.0.1:$http_port/healthz" >/dev/null 2>&1; then break; fi
  sleep 0.1
done
cd "$here"
LAVIRA_TEST_GRPC="127.0.0.1:$grpc_port" LAVIRA_TEST_HTTP="127.0.0.1:$http_port" \
  "$venv/bin/python" -m pytest -q tests "$@" || { echo "--- server log"; cat "$data/server.log"; exit 1; }
