//! The tensors of a PyTorch checkpoint (`torch.save`'s zip archive), read in Rust with
//! candle's pickle reader: no Python at run time (issue 18). A lab's checkpoint is rarely a
//! bare `state_dict`: DUET and GOAT save `{"vln_bert": {"epoch", "state_dict", "optimizer"}}`,
//! others `{"model": …}` or `{"state_dict": …}`, so the state_dict is looked for under those
//! keys, a few levels down.

use std::io::{BufReader, Read};
use std::path::Path;

use candle::pickle::{Object, Stack, TensorInfo};
use candle::{DType, Device, Tensor};

/// Keys a state_dict is nested under, tried in this order at each level.
const NESTING_KEYS: &[&str] = &["state_dict", "model", "vln_bert", "module", "net"];
/// How deep the state_dict may be nested.
const MAX_DEPTH: usize = 3;

/// A state_dict read from a file.
#[derive(Debug)]
pub struct StateDict {
    /// Its tensors (as f32) by name.
    pub tensors: Vec<(String, Tensor)>,
    /// The keys it was nested under (empty: the top level).
    pub keys: Vec<String>,
}

/// The state_dict of a `torch.save` archive. Errors are messages for the caller to put after
/// the file's name.
pub fn read_state_dict(path: &Path) -> Result<StateDict, String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut zip = zip::ZipArchive::new(BufReader::new(file))
        .map_err(|e| format!("not a torch.save archive: {e}"))?;
    let pickle = zip
        .file_names()
        .filter_map(|n| n.ok())
        .find(|n| n.ends_with("data.pkl"))
        .map(|n| n.into_owned())
        .ok_or("not a torch.save archive: no data.pkl in it")?;
    let dir = pickle
        .strip_suffix(".pkl")
        .expect("ends with it")
        .to_string();
    let object = {
        let entry = zip.by_name(&pickle).map_err(|e| format!("{pickle}: {e}"))?;
        let mut stack = Stack::empty();
        stack
            .read_loop(&mut BufReader::new(entry))
            .map_err(|e| format!("{pickle}: {e}"))?;
        stack.finalize().map_err(|e| format!("{pickle}: {e}"))?
    };
    let mut keys = Vec::new();
    let entries = find_state_dict(object, Path::new(&dir), &mut keys, 0).ok_or(
        "no state_dict in it: neither at the top nor under state_dict, model, vln_bert, \
         module or net",
    )?;
    let mut tensors = Vec::new();
    for (name, value) in entries {
        let Ok(Some(info)) = value.into_tensor_info(name, Path::new(&dir)) else {
            continue;
        };
        let t = read_tensor(&mut zip, &info).map_err(|e| format!("tensor {}: {e}", info.name))?;
        tensors.push((info.name, t));
    }
    Ok(StateDict { tensors, keys })
}

/// The first dict, depth first through [`NESTING_KEYS`], that holds at least one tensor.
fn find_state_dict(
    object: Object,
    dir: &Path,
    keys: &mut Vec<String>,
    depth: usize,
) -> Option<Vec<(Object, Object)>> {
    let entries = match object {
        Object::Dict(entries) => entries,
        // A scripted module's state: `__torch__.Module` built from its dict.
        Object::Build { args, .. } => return find_state_dict(*args, dir, keys, depth),
        _ => return None,
    };
    let holds_tensors = entries
        .iter()
        .any(|(k, v)| matches!(v.clone().into_tensor_info(k.clone(), dir), Ok(Some(_))));
    if holds_tensors {
        return Some(entries);
    }
    if depth >= MAX_DEPTH {
        return None;
    }
    for key in NESTING_KEYS {
        let found = entries
            .iter()
            .find(|(k, _)| *k == Object::Unicode(key.to_string()))
            .map(|(_, v)| v.clone());
        if let Some(inner) = found {
            keys.push(key.to_string());
            if let Some(dict) = find_state_dict(inner, dir, keys, depth + 1) {
                return Some(dict);
            }
            keys.pop();
        }
    }
    None
}

/// One tensor's bytes from the archive, as f32.
fn read_tensor<R: Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    info: &TensorInfo,
) -> Result<Tensor, String> {
    let mut entry = zip
        .by_name(&info.path)
        .map_err(|e| format!("{}: {e}", info.path))?;
    let layout = &info.layout;
    let fortran = layout.is_fortran_contiguous() && !layout.is_contiguous();
    if !layout.is_contiguous() && !fortran {
        return Err(format!("a strided view ({layout:?}) cannot be read"));
    }
    let skip = (layout.start_offset() * info.dtype.size_in_bytes()) as u64;
    std::io::copy(&mut entry.by_ref().take(skip), &mut std::io::sink())
        .map_err(|e| e.to_string())?;
    let dims = layout.dims();
    let count: usize = dims.iter().product();
    let mut bytes = vec![0u8; count * info.dtype.size_in_bytes()];
    entry
        .read_exact(&mut bytes)
        .map_err(|e| format!("{}: {e} (the archive is cut short?)", info.path))?;
    let stored: Vec<usize> = if fortran {
        dims.iter().rev().copied().collect()
    } else {
        dims.to_vec()
    };
    let tensor = Tensor::from_raw_buffer(&bytes, info.dtype, &stored, &Device::Cpu)
        .map_err(|e| e.to_string())?;
    let tensor = if fortran {
        let order: Vec<usize> = (0..dims.len()).rev().collect();
        tensor.permute(order).map_err(|e| e.to_string())?
    } else {
        tensor
    };
    tensor.to_dtype(DType::F32).map_err(|e| e.to_string())
}
