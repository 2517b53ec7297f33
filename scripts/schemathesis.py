#!/usr/bin/env python3
"""Fuzzes the running API against its own OpenAPI document with Schemathesis.

Starts `icod server` on a free loopback port with a temporary data directory, makes an admin, a
worker and a reader token, submits a tiny chain (so the listings have something in them), and
runs `schemathesis run` against `/api/openapi.json` once per token. A run fails on a 5xx, a
status code the document does not list for the operation, or a response that does not match
its schema. Exits non-zero when any run failed; prints the test cases each token sent.

Builds nothing: pass the `icod` binary (default `target/debug/icod`, what `cargo build` builds;
`cargo test --workspace` builds the same program as `target/debug/icod-under-test`).

    scripts/schemathesis.py [--icod target/debug/icod] [--max-examples 30] [--seed 1]
"""

import argparse
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

# The event stream never ends while the server runs: a generated request would hang until the
# request timeout, once per test case, and teaches nothing the other routes do not.
EXCLUDED_PATHS = ["/api/v1/events"]

CHECKS = ",".join(
    [
        "not_a_server_error",
        "status_code_conformance",
        "content_type_conformance",
        "response_schema_conformance",
    ]
)

TINY = """
name = "schemathesis"
chain = ["L", "S"]

[dataset.synthetic]
seed = 5
houses = 2
unseen_houses = 1
paths_per_house = 6

[models.L]
preset = "tiny-s"

[models.S]
preset = "tiny-s"

[s1]
iterations = 3
batch_size = 4
eval_every = 3
"""


def start_server(icod, data, admin):
    """`icod server` on 127.0.0.1:0; returns the process and its base URL."""
    proc = subprocess.Popen(
        [icod, "server", "--bind", "127.0.0.1:0", "--data-dir", str(data)],
        env={**os.environ, "ICOD_ADMIN_TOKEN": admin},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    log = data / "server.log"
    found = {}
    ready = threading.Event()

    def drain():
        # N.B. keep reading stderr after the address, or the server blocks on a full pipe.
        with open(log, "w") as out:
            for line in proc.stderr:
                out.write(line)
                out.flush()
                if "listening on http://" in line and "url" not in found:
                    found["url"] = "http://" + line.split("listening on http://")[1].split()[0]
                    ready.set()
        ready.set()

    threading.Thread(target=drain, daemon=True).start()
    if not ready.wait(60) or "url" not in found:
        proc.kill()
        sys.exit(f"icod server did not start; its log:\n{log.read_text()}")
    return proc, found["url"]


def icod_out(icod, *args, env=None):
    r = subprocess.run(
        [icod, *args], capture_output=True, text=True, env={**os.environ, **(env or {})}
    )
    if r.returncode != 0:
        sys.exit(f"icod {' '.join(args)} failed ({r.returncode}):\n{r.stderr}")
    return r.stdout.strip()


def api(url, method, path, token, body=None, extra=None):
    headers = {"Authorization": f"Bearer {token}", **(extra or {})}
    if body is not None:
        headers["Content-Type"] = "application/json"
    req = urllib.request.Request(
        url + path,
        method=method,
        data=None if body is None else json.dumps(body).encode(),
        headers=headers,
    )
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        sys.exit(f"{method} {path}: {e.code} {e.read().decode(errors='replace')}")


def fixtures(url, tokens, chain):
    """Real ids for the routes that take one, so requests reach the handlers' logic instead of
    a 404: the chain and its first stage, a registered worker (polled with `wait=0`, so a long
    poll never stalls a run) and a lease on that stage."""
    detail = api(url, "GET", f"/api/v1/chains/{chain}", tokens["reader"])
    stage = detail["stages"][0]["id"]
    registered = api(url, "POST", "/api/v1/workers/register", tokens["worker"], {"name": "fuzz"})
    worker = registered["id"]
    # N.B. a server whose lease protocol wants the key registration returned, as a header.
    key = {"Icod-Worker-Key": registered[k] for k in registered if "key" in k}
    grant = api(url, "POST", f"/api/v1/workers/{worker}/lease?wait=5", tokens["worker"], extra=key)
    lease = grant["lease_id"]
    blocks = [
        (r"^/api/v1/chains/\\{id\\}", {"path.id": chain}),
        (r"^/api/v1/stages/\\{id\\}", {"path.id": stage}),
        (r"^/api/v1/workers/\\{id\\}/lease$", {"path.id": worker, "query.wait": 0}),
        (r"^/api/v1/leases/\\{id\\}", {"path.id": lease}),
    ]
    out = [f"headers = {{ {', '.join(f'{k!r} = {v!r}' for k, v in key.items())} }}", ""] if key else []
    for regex, params in blocks:
        out.append("[[operations]]")
        out.append(f'include-path-regex = "{regex}"')
        out.append("parameters = { " + ", ".join(f'"{k}" = {json.dumps(v)}' for k, v in params.items()) + " }")
        out.append("")
    return "\n".join(out)


def count_cases(ndjson):
    """Test cases (each one request, re-sent while shrinking) from the NDJSON event log."""
    cases = failures = 0
    for line in ndjson.read_text().splitlines():
        event = json.loads(line)
        if "ScenarioFinished" in event:
            recorder = event["ScenarioFinished"].get("recorder", {})
            cases += len(recorder.get("cases", {}))
            for checks in recorder.get("checks", {}).values():
                failures += sum(1 for c in checks if c.get("status") == "FAILURE")
    return cases, failures


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--icod", default="target/debug/icod")
    parser.add_argument("--max-examples", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--keep", action="store_true", help="keep the temp dir (logs, reports)")
    args = parser.parse_args()
    icod = str(Path(args.icod).resolve())
    if not os.access(icod, os.X_OK):
        sys.exit(f"{args.icod}: no icod binary there (build it: cargo build -p icod)")
    if shutil.which("schemathesis") is None:
        sys.exit("schemathesis is not installed: python3 -m pip install schemathesis")

    tmp = Path(tempfile.mkdtemp(prefix="icod-schemathesis-"))
    data = tmp / "data"
    data.mkdir()
    admin = "icod_" + secrets.token_hex(32)
    server, url = start_server(icod, data, admin)
    failed = []
    try:
        tokens = {"admin": admin}
        for role in ["worker", "reader"]:
            tokens[role] = icod_out(
                icod, "token", "create", "--role", role, "--name", f"schemathesis {role}",
                "--data-dir", str(data),
            )
        spec = tmp / "tiny.toml"
        spec.write_text(TINY)
        chain = icod_out(icod, "submit", str(spec), "--server", url, "--token", admin)
        chain = chain.splitlines()[-1]
        config = tmp / "schemathesis.toml"
        config.write_text(fixtures(url, tokens, chain))
        print(f"server {url}, chain {chain}; fixed ids:\n{config.read_text()}", flush=True)

        for role, token in tokens.items():
            ndjson = tmp / f"{role}.ndjson"
            cmd = [
                "schemathesis", "--config-file", str(config), "run", f"{url}/api/openapi.json",
                "-H", f"Authorization: Bearer {token}",
                "--checks", CHECKS,
                "--max-examples", str(args.max_examples),
                "--seed", str(args.seed),
                "--request-timeout", "30",
                "--generation-database", "none",
                "--no-color",
                "--report", "ndjson", "--report-ndjson-path", str(ndjson),
            ]
            for path in EXCLUDED_PATHS:
                cmd += ["--exclude-path", path]
            started = time.monotonic()
            print(f"\n=== schemathesis as {role} ===", flush=True)
            r = subprocess.run(cmd)
            cases, failures = count_cases(ndjson) if ndjson.exists() else (0, 0)
            print(
                f"=== {role}: {cases} test cases (requests), {failures} failed checks, "
                f"exit {r.returncode}, {time.monotonic() - started:.0f} s ===",
                flush=True,
            )
            if r.returncode != 0:
                failed.append(role)
            if server.poll() is not None:
                failed.append("server exited")
                break
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(20)
        except subprocess.TimeoutExpired:
            server.kill()
        if failed or args.keep:
            print(f"logs and reports kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    if failed:
        sys.exit(f"schemathesis failed for: {', '.join(failed)}")
    print("schemathesis: every run passed")


if __name__ == "__main__":
    main()
