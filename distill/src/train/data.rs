//! Turning a chain spec's dataset section into a loaded [`Dataset`].

use std::path::{Path, PathBuf};

use anyhow::Context;
use icod_api::spec::DatasetSpec;

use crate::env::synth::{generate, SynthConfig};
use crate::env::Dataset;

/// The synthetic generator's config for a spec.
pub fn synth_config(s: &icod_api::spec::SyntheticSpec) -> SynthConfig {
    let d = SynthConfig::default();
    SynthConfig {
        seed: s.seed,
        train_houses: s.houses.unwrap_or(d.train_houses),
        unseen_houses: s.unseen_houses.unwrap_or(d.unseen_houses),
        paths_per_house: s.paths_per_house.unwrap_or(d.paths_per_house),
        feature_dim: s.feature_dim.unwrap_or(d.feature_dim),
        noise: s.noise.unwrap_or(d.noise),
        ..d
    }
}

/// Loads the dataset a spec names. Synthetic datasets are generated into
/// `cache/synth-{hash of the config}` once and reused (generation is deterministic, so a
/// cached copy is the same bytes); R2R paths are taken relative to `data_root` and must stay
/// inside it (no absolute path, no `..`), and a fingerprint in the spec must match.
pub fn open_dataset(spec: &DatasetSpec, cache: &Path, data_root: &Path) -> anyhow::Result<Dataset> {
    match spec {
        DatasetSpec::Synthetic(s) => {
            let cfg = synth_config(s);
            let key = serde_json::to_string(&cfg).expect("config serialises");
            let digest = {
                use sha2::{Digest, Sha256};
                hex::encode(&Sha256::digest(key.as_bytes())[..8])
            };
            let dir = cache.join(format!("synth-{digest}"));
            let marker = dir.join("synth.json");
            if !marker.is_file() {
                let tmp = cache.join(format!("synth-{digest}.partial"));
                if tmp.exists() {
                    std::fs::remove_dir_all(&tmp)
                        .with_context(|| format!("removing {}", tmp.display()))?;
                }
                generate(&cfg, &tmp)?;
                if dir.exists() {
                    std::fs::remove_dir_all(&dir)
                        .with_context(|| format!("removing {}", dir.display()))?;
                }
                std::fs::rename(&tmp, &dir)
                    .with_context(|| format!("moving the dataset to {}", dir.display()))?;
            }
            Ok(Dataset::load(&dir)?)
        }
        DatasetSpec::R2r(r) => {
            // N.B. `ChainSpec::validate` refuses such a path at submission; this keeps a spec
            // stored before that check (or built by hand) from reading outside `data_root`.
            r.check_path()?;
            let dir: PathBuf = data_root.join(&r.path);
            let tokenizer = r.tokenizer.as_ref().map(|t| dir.join(t));
            let ds = Dataset::load_with_tokenizer(&dir, tokenizer.as_deref())?;
            if let Some(want) = &r.fingerprint {
                anyhow::ensure!(
                    ds.fingerprint() == want,
                    "{}: dataset fingerprint {} differs from the spec's {want}",
                    dir.display(),
                    ds.fingerprint()
                );
            }
            Ok(ds)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use icod_api::spec::R2rSpec;

    #[test]
    fn an_r2r_path_outside_the_data_root_is_refused_before_anything_is_read() {
        let root = tempfile::tempdir().unwrap();
        let inner = root.path().join("root");
        std::fs::create_dir(&inner).unwrap();
        for (path, words) in [
            ("../", "no '..' component"),
            ("a/../../b", "no '..' component"),
            ("/etc", "not absolute"),
            ("", "must not be empty"),
        ] {
            let spec = DatasetSpec::R2r(R2rSpec {
                path: path.into(),
                fingerprint: None,
                tokenizer: None,
            });
            let e = open_dataset(&spec, root.path(), &inner)
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("dataset.r2r.path: "), "{path:?}: {e}");
            assert!(e.contains(words), "{path:?}: {e}");
            // A tokenizer file is held to the same rule, inside the dataset directory.
            if !path.is_empty() {
                let spec = DatasetSpec::R2r(R2rSpec {
                    path: "data".into(),
                    fingerprint: None,
                    tokenizer: Some(path.into()),
                });
                let e = open_dataset(&spec, root.path(), &inner)
                    .unwrap_err()
                    .to_string();
                assert!(e.starts_with("dataset.r2r.tokenizer: "), "{path:?}: {e}");
                assert!(e.contains(words), "{path:?}: {e}");
            }
        }
    }
}
