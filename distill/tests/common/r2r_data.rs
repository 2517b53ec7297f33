//! Where the tests find real R2R data: the val_unseen split vendored in the repository
//! (`data/r2r-val-unseen`, see `data/README.md`), and a full R2R folder — all three splits and
//! all 90 Matterport graphs — only when `ICOD_R2R_DIR` names one. icod-distill's unit tests and
//! the CLI's `eval_cli` include this file too (`#[path]`), so the lookup is written once.
#![allow(dead_code)] // N.B. each including test binary uses a different part of this file.

use std::io::Write;
use std::path::{Path, PathBuf};

/// The environment variable naming a full R2R folder.
pub const FULL_R2R_VAR: &str = "ICOD_R2R_DIR";

/// `data/r2r-val-unseen`: `R2R_val_unseen.json` (783 paths, 2349 instructions) and the
/// connectivity files of its 11 scans.
pub fn vendored_r2r() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/r2r-val-unseen");
    assert!(
        dir.join("R2R_val_unseen.json").is_file(),
        "the vendored R2R val_unseen data must be at {}",
        dir.display()
    );
    dir
}

/// The full R2R folder named by `ICOD_R2R_DIR`, or `None` after printing one line saying that
/// `test` was skipped and why. An empty value counts as unset; a value that names something
/// other than a full R2R folder fails the test rather than skipping it.
pub fn full_r2r(test: &str) -> Option<PathBuf> {
    let dir = match std::env::var_os(FULL_R2R_VAR) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => {
            // N.B. straight to the stderr handle: libtest captures `eprintln!` of passing tests,
            // and a skip nobody sees is a silent pass.
            let _ = writeln!(
                std::io::stderr(),
                "skipped: full-R2R test {test} needs {FULL_R2R_VAR} (a full R2R folder)"
            );
            return None;
        }
    };
    for file in ["R2R_train.json", "R2R_val_seen.json", "R2R_val_unseen.json"] {
        assert!(
            dir.join(file).is_file(),
            "{FULL_R2R_VAR}={} is not a full R2R folder: it has no {file}",
            dir.display()
        );
    }
    Some(dir)
}
