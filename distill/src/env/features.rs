//! Panorama view features: one (36, D) float32 matrix per viewpoint, keyed `{scan}_{viewpoint}`.
//!
//! Two on-disk forms are read, so that the files GOAT and DUET ship work unchanged:
//! - HDF5 as h5py writes them (one dataset per key at the root), through the pure-Rust
//!   `hdf5-reader` (no libhdf5 on a lab's robots); f64 and f16 datasets are converted to f32;
//! - safetensors with the same keys (what the synthetic generator writes).
//!
//! Every file under `features/` is read at load time. Features are held in memory: a real R2R
//! CLIP-B/16 file is ~1.1 GB of f32, which a training machine holds easily, and random access per
//! step must not touch the disk.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::error::{EnvError, Result};
use super::graph::VIEWS;

/// All view features of a dataset.
#[derive(Debug, Clone, Default)]
pub struct FeatureStore {
    dim: usize,
    by_key: HashMap<String, (Arc<[f32]>, usize)>,
    files: Vec<PathBuf>,
}

/// The key GOAT/DUET use for a viewpoint's features.
pub fn feature_key(scan: &str, viewpoint: &str) -> String {
    format!("{scan}_{viewpoint}")
}

impl FeatureStore {
    /// Reads every `.hdf5`/`.h5`/`.safetensors` file in `dir` (sorted by name). Returns `None`
    /// when the directory does not exist: a dataset may come without features (the real R2R
    /// annotations here do), which evaluation of given trajectories does not need.
    pub fn load_dir(dir: &Path) -> Result<Option<Self>> {
        if !dir.is_dir() {
            return Ok(None);
        }
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| EnvError::io(dir, e))?
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .filter(|p| matches!(extension(p).as_deref(), Some("hdf5" | "h5" | "safetensors")))
            .collect();
        files.sort();
        if files.is_empty() {
            return Ok(None);
        }
        let mut store = FeatureStore::default();
        for file in &files {
            match extension(file).as_deref() {
                Some("safetensors") => store.read_safetensors(file)?,
                _ => store.read_hdf5(file)?,
            }
        }
        Ok(Some(store))
    }

    /// Feature width D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn len(&self) -> usize {
        self.by_key.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_key.is_empty()
    }

    /// The files the features came from, in the order read.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// The (36, D) row-major matrix of one viewpoint.
    pub fn get(&self, scan: &str, viewpoint: &str) -> Result<&[f32]> {
        let key = feature_key(scan, viewpoint);
        match self.by_key.get(&key) {
            Some((data, _)) => Ok(data),
            None => Err(EnvError::MissingFeatures {
                path: self.files.first().cloned().unwrap_or_default(),
                key,
                scan: scan.to_string(),
                viewpoint: viewpoint.to_string(),
            }),
        }
    }

    /// Checks that a viewpoint has features, naming the file that should have held them.
    pub fn require(&self, scan: &str, viewpoint: &str) -> Result<()> {
        self.get(scan, viewpoint).map(|_| ())
    }

    fn insert(&mut self, file: &Path, key: String, shape: &[usize], data: Vec<f32>) -> Result<()> {
        let bad = |message: String| EnvError::BadFeatures {
            path: file.to_path_buf(),
            key: key.clone(),
            message,
        };
        if shape.len() != 2 || shape[0] != VIEWS || shape[1] == 0 {
            return Err(bad(format!("shape {shape:?}, expected ({VIEWS}, D)")));
        }
        if self.dim == 0 {
            self.dim = shape[1];
        } else if self.dim != shape[1] {
            return Err(bad(format!(
                "feature width {} differs from {} of the keys read before",
                shape[1], self.dim
            )));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!("non-finite value at element {i}")));
        }
        let file_index = self.file_index(file);
        self.by_key.insert(key, (data.into(), file_index));
        Ok(())
    }

    fn file_index(&mut self, file: &Path) -> usize {
        match self.files.iter().position(|f| f == file) {
            Some(i) => i,
            None => {
                self.files.push(file.to_path_buf());
                self.files.len() - 1
            }
        }
    }

    fn read_safetensors(&mut self, file: &Path) -> Result<()> {
        use safetensors::{Dtype, SafeTensors};
        let bytes = std::fs::read(file).map_err(|e| EnvError::io(file, e))?;
        let tensors = SafeTensors::deserialize(&bytes)
            .map_err(|e| EnvError::invalid(file, format!("not a safetensors file: {e}")))?;
        self.file_index(file);
        let mut names: Vec<String> = tensors.names().into_iter().map(String::from).collect();
        names.sort();
        for name in names {
            let view = tensors
                .tensor(&name)
                .map_err(|e| EnvError::invalid(file, format!("{name}: {e}")))?;
            let raw = view.data();
            let data: Vec<f32> = match view.dtype() {
                Dtype::F32 => raw
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
                Dtype::F64 => raw
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
                    .collect(),
                Dtype::F16 => raw
                    .chunks_exact(2)
                    .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                    .collect(),
                other => {
                    return Err(EnvError::BadFeatures {
                        path: file.to_path_buf(),
                        key: name,
                        message: format!("dtype {other:?}, expected F32, F64 or F16"),
                    })
                }
            };
            let shape = view.shape().to_vec();
            self.insert(file, name, &shape, data)?;
        }
        Ok(())
    }

    fn read_hdf5(&mut self, file: &Path) -> Result<()> {
        use hdf5_reader::{ByteOrder, Datatype};
        let h5 = hdf5_reader::Hdf5File::open(file)
            .map_err(|e| EnvError::invalid(file, format!("not a readable HDF5 file: {e}")))?;
        let root = h5
            .root_group()
            .map_err(|e| EnvError::invalid(file, format!("root group: {e}")))?;
        let (_, mut names) = root
            .member_names()
            .map_err(|e| EnvError::invalid(file, format!("listing datasets: {e}")))?;
        names.sort();
        self.file_index(file);
        for name in names {
            let bad = |message: String| EnvError::BadFeatures {
                path: file.to_path_buf(),
                key: name.clone(),
                message,
            };
            let ds = root.dataset(&name).map_err(|e| bad(e.to_string()))?;
            let shape: Vec<usize> = ds.shape().iter().map(|&d| d as usize).collect();
            let count: usize = shape.iter().product();
            let data: Vec<f32> = match ds.dtype() {
                Datatype::FloatingPoint { size: 4, .. } => {
                    let mut out = vec![0f32; count];
                    ds.read_into(&mut out).map_err(|e| bad(e.to_string()))?;
                    out
                }
                Datatype::FloatingPoint { size: 8, .. } => {
                    let mut out = vec![0f64; count];
                    ds.read_into(&mut out).map_err(|e| bad(e.to_string()))?;
                    out.into_iter().map(|v| v as f32).collect()
                }
                Datatype::FloatingPoint {
                    size: 2,
                    byte_order,
                } => {
                    let raw = ds.read_raw_bytes().map_err(|e| bad(e.to_string()))?;
                    let big = matches!(byte_order, ByteOrder::BigEndian);
                    raw.chunks_exact(2)
                        .map(|c| {
                            let b = [c[0], c[1]];
                            if big {
                                half::f16::from_be_bytes(b).to_f32()
                            } else {
                                half::f16::from_le_bytes(b).to_f32()
                            }
                        })
                        .collect()
                }
                other => return Err(bad(format!("datatype {other:?}, expected a float"))),
            };
            self.insert(file, name.clone(), &shape, data)?;
        }
        Ok(())
    }
}

fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}
