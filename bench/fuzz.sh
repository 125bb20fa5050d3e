#!/usr/bin/env bash
# Fuzz the live service's HTTP API with schemathesis (`--checks all`) and print its counts.
#
#   bench/fuzz.sh [--pg] [--max-examples N] [--seed S] [-- extra schemathesis args]
#
# It starts `casog serve` on a free port with its own data folder in a temp dir (SQLite; --pg: a fresh
# PostgreSQL database on 127.0.0.1:5432, dropped afterwards), with an admin token from CASOG_ADMIN_TOKEN
# that every request carries — so it works whether authentication is on or off. Before fuzzing it
# stores two teleoperated deliveries and a dataset, and deploys a (fake) model, so that ids 1 and 2 exist
# and the routes reach past their 404s and 503s. Exit status: 0 when there were no server errors and no undocumented status codes.
#
# Install: .venv/bin/pip install -c constraints.txt schemathesis   (or `pip install -e '.[dev,server]'`)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PY:-$ROOT/.venv/bin/python}
ST=${ST:-$ROOT/.venv/bin/schemathesis}
CASOG=${CASOG:-$ROOT/.venv/bin/casog}

engine=sqlite max_examples=30 seed=1 extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --pg) engine=postgresql ;;
    --max-examples) max_examples=$2; shift ;;
    --seed) seed=$2; shift ;;
    --) shift; extra=("$@"); break ;;
    *) echo "usage: $0 [--pg] [--max-examples N] [--seed S] [-- schemathesis args]" >&2; exit 2 ;;
  esac
  shift
done
[ -x "$ST" ] || { echo "schemathesis is not installed: .venv/bin/pip install -c constraints.txt schemathesis" >&2; exit 2; }

tmp=$(mktemp -d)
pg_db=""
server=""
cleanup() {
  [ -n "$server" ] && kill "$server" 2>/dev/null && wait "$server" 2>/dev/null || true
  if [ -n "$pg_db" ]; then
    psql -q -h 127.0.0.1 -U postgres -d postgres -c "DROP DATABASE IF EXISTS \"$pg_db\" WITH (FORCE)" || true
  fi
  if [ -n "${FUZZ_KEEP:-}" ]; then echo "kept $tmp" >&2; else rm -rf "$tmp"; fi
}
trap cleanup EXIT

port=$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
token="casog_fuzz_$("$PY" -c 'import secrets; print(secrets.token_hex(24))')"
while IFS='=' read -r name _; do unset "$name"; done < <(env | grep '^CASOG_' || true)
export CASOG_DATA_DIR="$tmp/data" CASOG_ADMIN_TOKEN="$token" CASOG_EMBEDDED_WORKER=false CASOG_REQUIRE_AUTH=true
if [ "$engine" = postgresql ]; then
  pg_db="casog_fuzz_$$"
  psql -q -h 127.0.0.1 -U postgres -d postgres -c "CREATE DATABASE \"$pg_db\""
  export CASOG_DATABASE_URL="postgresql+psycopg://postgres@127.0.0.1:5432/$pg_db"
else
  export CASOG_DATABASE_URL="sqlite:///$tmp/data/casog.db"
fi

# A model to serve, so that the policy endpoint answers (instead of 503 "nothing deployed"): the tests'
# fake policy (tests/backend/fakes.py, a real code path that answers a fixed action) — the fuzz is of the
# HTTP layer, not of the network.
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" CASOG_POLICY_LOADER=tests.backend.fakes:load_policy
model_id=$("$PY" - "$tmp/model" <<'SEED'
import json
import sys
from pathlib import Path

from backend.app import startup
from backend.runtime import Runtime
from backend.services import registry
from backend.settings import get_settings

run = Path(sys.argv[1])
run.mkdir()
(run / "model.safetensors").write_bytes(b"fake weights")
(run / "config.json").write_text(json.dumps({"image_shape": [140, 140], "fake": {"action": 0}}))
rt = Runtime(get_settings())
startup(rt)
with rt.sessions() as db:
    print(registry.register(db, rt.blobs, rt.journal_dir, run, name="fuzz", algorithm="casog", job_id=None,
                            dataset_id=None, metrics={}, training_hours=None).id)
rt.close()
SEED
)

"$CASOG" serve --host 127.0.0.1 --port "$port" --no-viewer --log-level warning >"$tmp/serve.log" 2>&1 &
server=$!
url="http://127.0.0.1:$port"
for _ in $(seq 1 1500); do  # up to 5 minutes on a loaded machine
  curl -sf "$url/readyz" >/dev/null 2>&1 && break
  kill -0 "$server" 2>/dev/null || { echo "casog serve exited:" >&2; tail -30 "$tmp/serve.log" >&2; exit 1; }
  sleep 0.2
done
curl -sf "$url/readyz" >/dev/null || { echo "casog serve did not become ready" >&2; tail -30 "$tmp/serve.log" >&2; exit 1; }

auth=(-H "Authorization: Bearer $token")
for s in 1 2; do
  curl -sf "${auth[@]}" -H 'Content-Type: application/json' -o /dev/null "$url/api/v1/teleop/save" \
    -d "{\"phantom_id\": \"default\", \"seed\": $s, \"actions\": [0, 0, 0, 1, 0]}" \
    || { echo "seeding an episode failed" >&2; tail -30 "$tmp/serve.log" >&2; exit 1; }
done
curl -sf "${auth[@]}" -H 'Content-Type: application/json' -o /dev/null "$url/api/v1/datasets" \
  -d '{"name": "fuzz-seed", "filter": {}}' || { echo "seeding a dataset failed" >&2; exit 1; }
curl -sf "${auth[@]}" -H 'Content-Type: application/json' -o /dev/null "$url/api/v1/deployments" \
  -d "{\"model_id\": $model_id, \"override_reason\": \"bench/fuzz.sh: a fake policy to fuzz the endpoint\"}" \
  || { echo "deploying the fake model failed" >&2; tail -30 "$tmp/serve.log" >&2; exit 1; }

# FastAPI builds the schema on its first request (seconds on a loaded machine); then it is cached.
curl -sf --max-time 120 "${auth[@]}" -o /dev/null "$url/openapi.json" || { echo "no /openapi.json" >&2; exit 1; }

# Two runs: revoking tokens comes last, alone — it revokes the fuzzer's own token (id 1) sooner or later,
# after which every request is a (documented) 401.
revoke="DELETE /api/v1/tokens/{token_id}"
rc=0
for pass in main revoke; do
  if [ "$pass" = main ]; then select=(--exclude-name "$revoke"); else select=(--include-name "$revoke"); fi
  echo "+ schemathesis run $url/openapi.json --checks all --max-examples $max_examples --seed $seed ${select[*]} (engine: $engine)"
  set +e
  "$ST" run "$url/openapi.json" --checks all --max-examples "$max_examples" --seed "$seed" "${select[@]}" \
    --header "Authorization: Bearer $token" --request-timeout 30 --workers 1 \
    --report ndjson --report-ndjson-path "$tmp/$pass.ndjson" --output-truncate true \
    "${extra[@]}" >"$tmp/$pass.log" 2>&1
  status=$?
  set -e
  [ $status -eq 0 ] || rc=$status
  sed -n '/^=* SUMMARY =*$/,$p' "$tmp/$pass.log"
  if ! grep -qE "^=* SUMMARY" "$tmp/$pass.log"; then
    tail -40 "$tmp/$pass.log"; echo "error: the $pass run did not complete: its counts are missing below" >&2; rc=2
  fi
done
if [ -n "${FUZZ_KEEP:-}" ]; then grep -B2 -A30 -E "Server error|Undocumented status" "$tmp"/*.log | head -400 || true; fi
echo
"$PY" - "$tmp"/main.ndjson "$tmp"/revoke.ndjson <<'EOF'
"""Count the runs' responses and failed checks from schemathesis' ndjson events."""
import collections
import json
import sys

codes: collections.Counter[int] = collections.Counter()
failed: collections.Counter[str] = collections.Counter()
for line in (line for path in sys.argv[1:] for line in open(path)):
    event = json.loads(line).get("ScenarioFinished")
    if not event:
        continue
    recorder = event["recorder"]
    for interaction in recorder.get("interactions", {}).values():
        if interaction.get("response"):
            codes[interaction["response"]["status_code"]] += 1
    for checks in recorder.get("checks", {}).values():
        for check in checks:
            if check["status"] == "failure":
                failed[check["name"]] += 1
print(f"responses: {sum(codes.values())}; by status: {dict(sorted(codes.items()))}")
print(f"server errors (5xx): {sum(n for c, n in codes.items() if c >= 500)}; failed not_a_server_error checks: "
      f"{failed['not_a_server_error']}")
print(f"undocumented status codes (failed status_code_conformance checks): {failed['status_code_conformance']}")
print("all failed checks:", dict(sorted(failed.items())) or "none")
EOF
if grep -q Traceback "$tmp/serve.log"; then echo "the service logged tracebacks:"; grep -A3 -B1 "^[A-Za-z]*Error" "$tmp/serve.log" | head -40; fi
exit "$rc"
