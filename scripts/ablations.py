#!/usr/bin/env python3
"""Writes configs/ablations/ from configs/demo.toml: the paper's ablations on the demo houses.

Every file is the demo chain cut to L → B (S2 is where MAKD runs) with only `[kd]` changed, so
the rows of a table differ in exactly what the table varies. Run it after changing the demo:
`python3 scripts/ablations.py`; `api/src/spec/tests.rs` checks that every file still equals the
demo outside `name`, `chain` and `[kd]`, and that the Table 4 files are the paper's rows.
"""

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ABILITIES = ["text", "visual", "local", "global", "decision"]

# MAGIC Table 4 (tab:MAKD_ablation), rows #1-#11: the abilities whose knowledge is transferred.
TABLE4 = [
    ("01-all", "every meta-ability", ABILITIES),
    ("02-without-text", "every meta-ability but text", ["visual", "local", "global", "decision"]),
    ("03-without-visual", "every meta-ability but visual", ["text", "local", "global", "decision"]),
    ("04-without-local", "every meta-ability but local", ["text", "visual", "global", "decision"]),
    ("05-without-global", "every meta-ability but global", ["text", "visual", "local", "decision"]),
    ("06-without-decision", "every meta-ability but decision", ["text", "visual", "local", "global"]),
    ("07-only-text", "text alone", ["text"]),
    ("08-only-visual", "visual alone", ["visual"]),
    ("09-local-and-global", "local and global", ["local", "global"]),
    ("10-only-decision", "decision alone", ["decision"]),
    ("11-none", "no meta-ability (cross-entropy only)", []),
]


def abilities(on):
    return [f"abilities.{a} = {'true' if a in on else 'false'}" for a in ABILITIES]


def ablations():
    """(file stem, what it is, the [kd] lines)."""
    rows = []
    for stem, what, on in TABLE4:
        rows.append((f"table4-{stem}", f"Table 4 #{int(stem[:2])}: {what}", abilities(on)))
    # Beside the table: each of the two cross-modal encoders alone.
    for a in ["local", "global"]:
        rows.append((f"abilities-only-{a}", f"{a} alone (not a row of Table 4)", abilities([a])))
    for w in ["equal", "learned", "grad-adjust", "mkrw"]:
        rows.append((f"weighting-{w}", f"weighting = {w} (Fig. fig_mkrw)", [f'weighting = "{w}"']))
    for b in ["0", "03", "05", "07", "09"]:
        value = "0.0" if b == "0" else f"0.{b[1]}"
        rows.append((f"beta-{b}", f"MKTD β = {value} (Fig. fig_mktd_beta)", [f"beta = {value}"]))
    # Fig. fig_kd_type: one kind of meta-knowledge at a time. Logits are the decision ability's
    # only kind and the encoders have no logits, so feature- and attention-only leave the
    # decision ability out and logit-only keeps only it.
    encoders = ["text", "visual", "local", "global"]
    rows.append(("kd-kind-feat-only", "hidden features alone (Fig. fig_kd_type)",
                 abilities(encoders) + ["kinds.attn = false", "kinds.feat = true", "kinds.logits = false"]))
    rows.append(("kd-kind-attn-only", "attention maps alone (Fig. fig_kd_type)",
                 abilities(encoders) + ["kinds.attn = true", "kinds.feat = false", "kinds.logits = false"]))
    rows.append(("kd-kind-logits-only", "decision logits alone (Fig. fig_kd_type)",
                 abilities(["decision"]) + ["kinds.attn = false", "kinds.feat = false", "kinds.logits = true"]))
    return rows


def main():
    demo = (ROOT / "configs/demo.toml").read_text().splitlines()
    start = next(i for i, l in enumerate(demo) if l.startswith("chain = ")) + 1
    end = next(i for i, l in enumerate(demo) if l == "[kd]")
    while demo[end - 1].startswith("#"):
        end -= 1
    body = demo[start:end]
    out = ROOT / "configs/ablations"
    for old in out.glob("*.toml"):
        old.unlink()
    for stem, what, kd in ablations():
        head = [
            f"# Ablation {what}: the demo's L → B on the demo houses; only [kd] differs from",
            f"# configs/demo.toml. Written by scripts/ablations.py. "
            f"`icod run configs/ablations/{stem}.toml --out runs/{stem} --until s2:L>B`.",
            f'name = "{stem}"',
            'chain = ["L", "B"]',
        ]
        (out / f"{stem}.toml").write_text("\n".join(head + body + ["[kd]"] + kd) + "\n")


if __name__ == "__main__":
    main()
