#!/usr/bin/env bash
# Runs the server package's test executables, as `cargo test --workspace` built them, under
# the command given (e.g. `env ICOD_TEST_POSTGRES=postgres://…`), from the package's folder as
# cargo would. Builds nothing new: it asks cargo for the executables of the workspace's test
# build, whose features and flags are those of the README's test command.
set -euo pipefail
cd "$(dirname "$0")/.."
mapfile -t executables < <(
  cargo test --workspace --no-run --message-format=json 2>/dev/null | python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if (m.get("reason") == "compiler-artifact" and m.get("executable")
            and m["target"]["name"] in ("icod_server", "api")
            and m["manifest_path"].endswith("/server/Cargo.toml")):
        print(m["executable"])
')
[ "${#executables[@]}" -eq 2 ] || { echo "expected the server's 2 test executables, found: ${executables[*]}" >&2; exit 1; }
cd server
for exe in "${executables[@]}"; do
  echo "== $(basename "$exe") $*"
  "$@" "$exe"
done
