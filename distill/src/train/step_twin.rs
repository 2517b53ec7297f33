//! What a PyTorch twin of `icod bench step` checks itself against (issue 15).
//!
//! `scripts/pytorch_twin.py` is icod's agent and its training iteration written independently
//! in PyTorch, to time the same work in both. A timing means something only if both sides
//! compute the same function, so [`write_twin_reference`] writes, for an architecture and a
//! batch, everything the twin needs to prove that first:
//!
//! - `weights.safetensors`: the agent the bench starts from (seed 0), under icod's names;
//! - `inputs.safetensors`: the bench's fixed walk ([`StepInputs`], integer ids as i64);
//! - `gradients.safetensors`: every variable's gradient of the iteration's loss, dropout off;
//! - `twin.json`: the config, batch, decisions, optimizer, and that loss, the global gradient
//!   norm before clipping, and the loss after one AdamW step from it.
//!
//! Dropout is off in the reference because the two frameworks draw different masks; the twin
//! times its iterations with dropout on, as the bench does.

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context;
use candle::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::bench_step::{iteration_loss, optimizer_config};
use super::optim::AdamW;
use super::trainer::named_vars;
use crate::model::{Agent, AgentConfig, StepInputs};

/// What [`write_twin_reference`] computed, as written to `twin.json`.
#[derive(Debug, Clone, Serialize)]
pub struct TwinReference {
    pub config: AgentConfig,
    pub batch: usize,
    pub decisions: usize,
    pub optimizer: TwinOptimizer,
    /// Trainable parameters of the agent, and its variables (tensors).
    pub parameters: u64,
    pub variables: usize,
    /// The iteration's loss at the initial weights, dropout off.
    pub loss: f32,
    /// The global L2 norm of the gradients, before clipping.
    pub grad_norm: f64,
    /// The same loss after one AdamW step.
    pub loss_after_step: f32,
}

/// The bench's AdamW, in the terms of `torch.optim.AdamW` and `clip_grad_norm_`.
#[derive(Debug, Clone, Serialize)]
pub struct TwinOptimizer {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Applied to matrices (rank > 1) only.
    pub weight_decay: f64,
    pub max_grad_norm: Option<f64>,
}

/// Writes the reference of the module docs into `dir` (created if absent).
pub fn write_twin_reference(
    cfg: &AgentConfig,
    batch: usize,
    decisions: usize,
    dir: &Path,
) -> anyhow::Result<TwinReference> {
    anyhow::ensure!(batch >= 1, "batch must be at least 1");
    anyhow::ensure!(decisions >= 1, "decisions must be at least 1");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let dev = Device::Cpu;
    let (agent, varmap) = Agent::build(cfg, 0, &dev)?;
    let x = StepInputs::new(&agent, batch)?;
    let vars = named_vars(&varmap);

    let weights: HashMap<String, Tensor> = vars
        .iter()
        .map(|(name, var)| Ok((name.clone(), var.as_tensor().copy()?)))
        .collect::<candle::Result<_>>()?;
    save(&weights, &dir.join("weights.safetensors"))?;
    save(&input_tensors(&x)?, &dir.join("inputs.safetensors"))?;

    // N.B. with dropout off the iteration draws nothing from the generator.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let loss = iteration_loss(&agent, &x, decisions, false, &mut rng)?;
    let grads = loss.backward()?;
    let gradients: HashMap<String, Tensor> = vars
        .iter()
        .map(|(name, var)| {
            let g = grads
                .get(var.as_tensor())
                .with_context(|| format!("{name} got no gradient"))?;
            Ok((name.clone(), g.clone()))
        })
        .collect::<anyhow::Result<_>>()?;
    save(&gradients, &dir.join("gradients.safetensors"))?;
    let opt = optimizer_config();
    let mut optimizer = AdamW::new(vars.clone(), opt)?;
    let info = optimizer.step_with(&grads)?;
    let after = iteration_loss(&agent, &x, decisions, false, &mut rng)?;

    let reference = TwinReference {
        config: cfg.clone(),
        batch,
        decisions,
        optimizer: TwinOptimizer {
            lr: opt.lr,
            beta1: opt.beta1,
            beta2: opt.beta2,
            eps: opt.eps,
            weight_decay: opt.weight_decay,
            max_grad_norm: opt.max_grad_norm,
        },
        parameters: agent.param_count(),
        variables: vars.len(),
        loss: loss.to_scalar()?,
        grad_norm: info.grad_norm,
        loss_after_step: after.to_scalar()?,
    };
    let json = serde_json::to_string_pretty(&reference)?;
    std::fs::write(dir.join("twin.json"), json + "\n")
        .with_context(|| format!("writing {}", dir.join("twin.json").display()))?;
    Ok(reference)
}

/// The fixed walk under the names the twin reads; ids as i64 (PyTorch's index type).
fn input_tensors(x: &StepInputs) -> candle::Result<HashMap<String, Tensor>> {
    Ok(HashMap::from([
        ("tokens".to_string(), x.tokens.to_dtype(DType::I64)?),
        ("text_mask".to_string(), x.text_mask.clone()),
        ("feats".to_string(), x.pano.feats.clone()),
        ("angles".to_string(), x.pano.angles.clone()),
        ("view_mask".to_string(), x.pano.mask.clone()),
        (
            "view_to_node".to_string(),
            x.view_to_node.to_dtype(DType::I64)?,
        ),
        ("node_mask".to_string(), x.node_mask.clone()),
        ("node_visited".to_string(), x.node_visited.clone()),
        ("node_steps".to_string(), x.node_steps.to_dtype(DType::I64)?),
        ("node_dist".to_string(), x.node_dist.clone()),
    ]))
}

fn save(tensors: &HashMap<String, Tensor>, path: &Path) -> anyhow::Result<()> {
    candle::safetensors::save(tensors, path).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference reloads: the written weights give an agent whose loss on the written
    /// walk is the written loss, every variable has a non-zero gradient, and the gradients'
    /// norm is the written norm — so a twin that matches these files matches icod.
    #[test]
    fn the_reference_round_trips_and_every_variable_has_a_gradient() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = AgentConfig::preset("tiny-s").unwrap();
        let r = write_twin_reference(&cfg, 2, 2, dir.path()).unwrap();
        assert!(r.loss.is_finite() && r.loss > 0.0);
        assert_ne!(r.loss, r.loss_after_step, "the step changed nothing");

        let dev = Device::Cpu;
        let weights =
            candle::safetensors::load(dir.path().join("weights.safetensors"), &dev).unwrap();
        assert_eq!(weights.len(), r.variables);
        let count: usize = weights.values().map(|t| t.elem_count()).sum();
        assert_eq!(count as u64, r.parameters);

        // An agent of another seed, overwritten with the file's weights.
        let (agent, varmap) = Agent::build(&cfg, 5, &dev).unwrap();
        for (name, var) in named_vars(&varmap) {
            var.set(&weights[&name]).unwrap();
        }
        let x = StepInputs::new(&agent, 2).unwrap();
        let inputs =
            candle::safetensors::load(dir.path().join("inputs.safetensors"), &dev).unwrap();
        let tokens: Vec<Vec<i64>> = inputs["tokens"].to_vec2().unwrap();
        let expected: Vec<Vec<i64>> = x.tokens.to_dtype(DType::I64).unwrap().to_vec2().unwrap();
        assert_eq!(tokens, expected);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let loss = iteration_loss(&agent, &x, 2, false, &mut rng).unwrap();
        assert_eq!(loss.to_scalar::<f32>().unwrap(), r.loss);

        let grads =
            candle::safetensors::load(dir.path().join("gradients.safetensors"), &dev).unwrap();
        assert_eq!(grads.len(), r.variables);
        let mut sq = 0f64;
        for (name, g) in &grads {
            let s = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64;
            assert!(s > 0.0, "{name} has a zero gradient");
            sq += s;
        }
        assert!((sq.sqrt() - r.grad_norm).abs() <= 1e-4 * r.grad_norm);
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("twin.json")).unwrap())
                .unwrap();
        assert_eq!(json["batch"], 2);
        assert_eq!(json["optimizer"]["max_grad_norm"], 2.0);
        assert_eq!(json["config"]["hidden"], cfg.hidden);
    }
}
