#!/usr/bin/env python3
"""icod's training iteration against its PyTorch twin, interleaved on one CPU (issue 15).

For each preset: `icod bench step --write-twin` writes icod's agent, walk and reference once;
`scripts/pytorch_twin.py` checks PyTorch computes the same (loss, every gradient, one AdamW
step); then, round by round, each thread count times `icod bench step` (every `--shards`
choice that divides it) and the twin one after the other, so drifts of the machine hit both.
Prints a markdown table of the best and mean ms per iteration; `--json` writes every sample.

    python3 scripts/bench_vs_pytorch.py [--icod target/release/icod] [--before OLD_ICOD]
        [--presets tiny-l,tiny-s,paper-s,paper-l] [--threads 1,2] [--rounds 2] [--seconds 5]

Run with the Python that has torch (pip install torch safetensors). `--before` adds a column
for another icod binary (e.g. a build of an older commit, without `--shards`: all its threads
are candle's), timed in the same rounds.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))


def icod_step(binary, preset, batch, decisions, threads, shards, seconds):
    """`shards=None`: a build without `--shards` (before data parallelism), whose `--threads`
    are all candle's."""
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads // (shards or 1)))
    args = [binary, "bench", "step", "--preset", preset, "--batch", str(batch), "--decisions",
            str(decisions), "--threads", str(threads), "--seconds", str(seconds), "--json"]
    if shards:
        args += ["--shards", str(shards)]
    out = subprocess.run(args, env=env, check=True, capture_output=True, text=True).stdout
    r = json.loads(out)
    return r["ms_per_iteration"], r.get("peak_rss_mib")


def twin_step(dir_, threads, seconds, check):
    args = [sys.executable, os.path.join(HERE, "pytorch_twin.py"), dir_, "--threads",
            str(threads), "--seconds", str(seconds), "--json"]
    if not check:
        args.append("--no-check")
    r = json.loads(subprocess.run(args, check=True, capture_output=True, text=True).stdout)
    return r


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--icod", default=os.path.join(HERE, "..", "target", "release", "icod"))
    ap.add_argument("--before", help="another icod binary, timed beside --icod")
    ap.add_argument("--presets", default="tiny-l,tiny-s,paper-s,paper-l")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--decisions", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json", help="also write every sample to this file")
    a = ap.parse_args()
    presets = a.presets.split(",")
    threads = [int(t) for t in a.threads.split(",")]
    samples = {}  # (preset, threads, who) → [ms]
    checks = {}
    with tempfile.TemporaryDirectory(prefix="icod-twin-") as tmp:
        for preset in presets:
            d = os.path.join(tmp, preset)
            subprocess.run([a.icod, "bench", "step", "--preset", preset, "--batch", str(a.batch),
                            "--decisions", str(a.decisions), "--write-twin", d],
                           check=True, capture_output=True)
            checks[preset] = twin_step(d, 1, 0.0, True)["check"]
            print(f"{preset}: PyTorch against icod {checks[preset]}", file=sys.stderr)
            for r in range(a.rounds):
                for t in threads:
                    for s in [s for s in range(1, t + 1) if t % s == 0 and s <= a.batch]:
                        ms, _ = icod_step(a.icod, preset, a.batch, a.decisions, t, s, a.seconds)
                        samples.setdefault((preset, t, f"icod shards={s}"), []).append(ms)
                    if a.before:
                        ms, _ = icod_step(a.before, preset, a.batch, a.decisions, t, None, a.seconds)
                        samples.setdefault((preset, t, "before"), []).append(ms)
                    ms = twin_step(d, t, a.seconds, False)["ms_per_iteration"]
                    samples.setdefault((preset, t, "pytorch"), []).append(ms)
                    print(f"{preset} round {r + 1}, {t} thread(s) done", file=sys.stderr)
            subprocess.run(["rm", "-rf", d])
    whos = sorted({k[2] for k in samples}, key=lambda w: (w != "pytorch", w))
    print(f"ms per training iteration, batch {a.batch}, {a.decisions} decisions; best / mean of "
          f"{a.rounds} rounds\n")
    print("| preset | threads | " + " | ".join(whos) + " |")
    print("|---|---:|" + "---:|" * len(whos))
    for preset in presets:
        for t in threads:
            cells = []
            for w in whos:
                v = samples.get((preset, t, w))
                cells.append(f"{min(v):.1f} / {statistics.mean(v):.1f}" if v else "")
            print(f"| {preset} | {t} | " + " | ".join(cells) + " |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(checks=checks, samples=[dict(preset=p, threads=t, who=w, ms=v)
                                                   for (p, t, w), v in samples.items()]), f, indent=2)


if __name__ == "__main__":
    main()
