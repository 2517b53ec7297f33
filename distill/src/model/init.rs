//! Seeded initialisation and parameter counting over a [`VarMap`].
//!
//! N.B. candle's `Init::Randn`/`Kaiming` draw from the CPU RNG, which cannot be seeded
//! (`Device::Cpu.set_seed` errors), so the agent creates its variables as constants and
//! [`init_varmap`] overwrites every one of them, visiting names in sorted order, from a ChaCha8
//! stream derived from `(seed, name)`. A variable's initial value therefore depends only on the
//! seed and its own name: adding a module does not shift the draws of the others.

use candle::{Result, Tensor};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use icod_api::agent::AgentConfig;

/// How a variable starts, decided by its name (BERT's `_init_weights`): LayerNorm scales 1,
/// biases 0, every other weight (linear, embedding, distance slope) N(0, `init_std`²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InitKind {
    Ones,
    Zeros,
    Normal(f64),
}

pub fn init_kind(name: &str, cfg: &AgentConfig) -> InitKind {
    if name.ends_with("LayerNorm.weight") {
        InitKind::Ones
    } else if name.ends_with(".bias") {
        InitKind::Zeros
    } else {
        InitKind::Normal(cfg.init_std)
    }
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The RNG of one variable: ChaCha8 seeded from the run seed and the variable's name.
fn var_rng(seed: u64, name: &str) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&fnv1a(name.as_bytes()).to_le_bytes());
    key[16..24].copy_from_slice(&(name.len() as u64).to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

/// Standard normal draws by Box–Muller (no extra dependency; exact enough for initialisation).
fn normals(rng: &mut ChaCha8Rng, n: usize, std: f64) -> Vec<f32> {
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        let u1: f64 = 1.0 - rng.gen::<f64>(); // (0, 1]: ln is finite
        let u2: f64 = rng.gen();
        let r = (-2.0 * u1.ln()).sqrt() * std;
        let t = std::f64::consts::TAU * u2;
        out.push((r * t.cos()) as f32);
        out.push((r * t.sin()) as f32);
    }
    out.truncate(n);
    out
}

/// Overwrites every variable of `varmap` with its seeded initial value.
pub fn init_varmap(varmap: &VarMap, cfg: &AgentConfig, seed: u64) -> Result<()> {
    let data = varmap.data().lock().expect("varmap lock poisoned");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let values = match init_kind(name, cfg) {
            InitKind::Ones => vec![1f32; n],
            InitKind::Zeros => vec![0f32; n],
            InitKind::Normal(std) => normals(&mut var_rng(seed, name), n, std),
        };
        let t = Tensor::from_vec(values, shape, var.device())?.to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}

/// Number of scalar parameters held by `varmap`.
pub fn param_count(varmap: &VarMap) -> u64 {
    varmap
        .all_vars()
        .iter()
        .map(|v| v.elem_count() as u64)
        .sum()
}

/// Parameters of the variables whose names start with `prefix` (e.g. `"text."`).
pub fn param_count_under(varmap: &VarMap, prefix: &str) -> u64 {
    let data = varmap.data().lock().expect("varmap lock poisoned");
    data.iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(_, v)| v.elem_count() as u64)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normals_have_the_asked_spread() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let v = normals(&mut rng, 20001, 0.02);
        assert_eq!(v.len(), 20001);
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64;
        assert!(mean.abs() < 1e-3, "{mean}");
        assert!((var.sqrt() - 0.02).abs() < 1e-3, "{}", var.sqrt());
    }

    #[test]
    fn streams_depend_on_seed_and_name() {
        let draw = |seed, name| normals(&mut var_rng(seed, name), 4, 1.0);
        assert_eq!(draw(1, "a.weight"), draw(1, "a.weight"));
        assert_ne!(draw(1, "a.weight"), draw(2, "a.weight"));
        assert_ne!(draw(1, "a.weight"), draw(1, "b.weight"));
    }
}
