//! AdamW whose state can be checkpointed, with gradient-norm clipping and linear warmup.
//!
//! candle's `AdamW` keeps its moments private, so a resumed run would restart them from zero
//! and drift from an uninterrupted one; this one exposes them as named tensors. Weight decay
//! is decoupled (Loshchilov & Hutter) and skipped for rank-≤1 variables — biases and norm
//! gains — as BERT-style training does.

use std::collections::HashMap;

use candle::{backprop::GradStore, DType, Result, Tensor, Var};

/// Hyperparameters of [`AdamW`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Linear warmup from 0 to `lr` over this many steps (0 = none).
    pub warmup_steps: usize,
    /// Global gradient-norm clip (the paper's training clips at 40); `None` = no clipping.
    pub max_grad_norm: Option<f64>,
}

impl AdamWConfig {
    /// A stage's optimizer: its lr, weight decay, warmup and clipping, Adam's usual betas.
    pub fn from_stage(settings: &icod_api::spec::StageSettings) -> Self {
        AdamWConfig {
            lr: settings.lr,
            weight_decay: settings.weight_decay,
            warmup_steps: settings.warmup_steps,
            max_grad_norm: Some(settings.max_grad_norm),
            ..Default::default()
        }
    }
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            warmup_steps: 0,
            max_grad_norm: Some(40.0),
        }
    }
}

struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    decay: bool,
}

/// AdamW over named variables.
pub struct AdamW {
    cfg: AdamWConfig,
    slots: Vec<Slot>,
    step: usize,
}

/// What one [`AdamW::step`] did, for logging.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// Learning rate used this step (after warmup).
    pub lr: f64,
}

impl AdamW {
    /// Variables are kept in name order, so state files list them deterministically.
    pub fn new(mut vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                let zeros = var.zeros_like()?;
                Ok(Slot {
                    decay: var.rank() > 1,
                    m: zeros.clone(),
                    v: zeros,
                    name,
                    var,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(AdamW {
            cfg,
            slots,
            step: 0,
        })
    }

    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// Steps taken so far.
    pub fn steps(&self) -> usize {
        self.step
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// The learning rate of the next step.
    pub fn current_lr(&self) -> f64 {
        let w = self.cfg.warmup_steps;
        if w == 0 || self.step >= w {
            self.cfg.lr
        } else {
            self.cfg.lr * (self.step + 1) as f64 / w as f64
        }
    }

    /// Back-propagates `loss` and takes one step.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<StepInfo> {
        let grads = loss.backward()?;
        self.step_with(&grads)
    }

    /// One step from gradients already computed. Variables without a gradient keep their
    /// moments and values (their decay is skipped too, as a frozen variable should be).
    pub fn step_with(&mut self, grads: &GradStore) -> Result<StepInfo> {
        let mut sq = 0f64;
        for s in &self.slots {
            if let Some(g) = grads.get(s.var.as_tensor()) {
                sq += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(DType::F64)?
                    .to_scalar::<f64>()?;
            }
        }
        let grad_norm = sq.sqrt();
        let scale = match self.cfg.max_grad_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        let lr = self.current_lr();
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bias1 = 1.0 - b1.powi(t);
        let bias2 = 1.0 - b2.powi(t);
        for s in &mut self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            let g = if scale != 1.0 {
                (g * scale)?
            } else {
                g.clone()
            };
            let m = ((&s.m * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&s.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let m_hat = (&m / bias1)?;
            let v_hat = (&v / bias2)?;
            let update = (m_hat / (v_hat.sqrt()? + self.cfg.eps)?)?;
            let mut value = s.var.as_tensor().clone();
            if s.decay && self.cfg.weight_decay > 0.0 {
                value = (value * (1.0 - lr * self.cfg.weight_decay))?;
            }
            s.var.set(&(value - (update * lr)?)?)?;
            s.m = m;
            s.v = v;
        }
        Ok(StepInfo { grad_norm, lr })
    }

    /// The moments as named tensors (`m.{var}`, `v.{var}`), for a resume checkpoint.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(self.slots.len() * 2);
        for s in &self.slots {
            out.push((format!("m.{}", s.name), s.m.clone()));
            out.push((format!("v.{}", s.name), s.v.clone()));
        }
        out
    }

    /// Restores moments and the step count saved by [`AdamW::state_tensors`].
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, step: usize) -> Result<()> {
        for s in &mut self.slots {
            for (prefix, slot) in [("m", &mut s.m), ("v", &mut s.v)] {
                let key = format!("{prefix}.{}", s.name);
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| candle::Error::Msg(format!("optimizer state lacks {key}")))?;
                if t.dims() != s.var.dims() {
                    candle::bail!(
                        "optimizer state {key} has shape {:?}, the variable {:?}",
                        t.dims(),
                        s.var.dims()
                    );
                }
                *slot = t.clone();
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::Device;

    fn var(values: &[f32], shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::from_slice(values, shape, &Device::Cpu).unwrap()).unwrap()
    }

    #[test]
    fn first_step_matches_hand_computed_adamw() {
        // One step of Adam from zero moments moves each weight by lr·sign(g) (bias-corrected),
        // and decoupled decay multiplies the weight by (1 − lr·wd) first.
        let w = var(&[1.0, -2.0, 3.0, 0.5], &[2, 2]);
        let b = var(&[1.0, 1.0], &[2]);
        let cfg = AdamWConfig {
            lr: 0.1,
            weight_decay: 0.5,
            max_grad_norm: None,
            ..Default::default()
        };
        let mut opt =
            AdamW::new(vec![("w".into(), w.clone()), ("b".into(), b.clone())], cfg).unwrap();
        let loss = ((w.as_tensor().sum_all().unwrap() * 2.0).unwrap()
            + b.as_tensor().sqr().unwrap().sum_all().unwrap())
        .unwrap();
        opt.backward_step(&loss).unwrap();
        let got: Vec<f32> = w.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        for (g, w0) in got.iter().zip([1.0f32, -2.0, 3.0, 0.5]) {
            let want = w0 * (1.0 - 0.1 * 0.5) - 0.1;
            assert!((g - want).abs() < 1e-5, "{g} vs {want}");
        }
        // Biases are not decayed.
        let got: Vec<f32> = b.as_tensor().to_vec1().unwrap();
        assert!((got[0] - 0.9).abs() < 1e-5, "{got:?}");
    }

    #[test]
    fn clipping_scales_the_gradient_to_the_max_norm() {
        let w = var(&[0.0, 0.0], &[1, 2]);
        let cfg = AdamWConfig {
            lr: 1.0,
            max_grad_norm: Some(1.0),
            weight_decay: 0.0,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], cfg).unwrap();
        let target = Tensor::new(&[[3.0f32, 4.0]], &Device::Cpu).unwrap();
        let loss = (w.as_tensor() * &target).unwrap().sum_all().unwrap();
        let info = opt.backward_step(&loss).unwrap();
        assert!((info.grad_norm - 5.0).abs() < 1e-6);
        // The second moment sees the clipped gradient: second step differs from unclipped.
        let state = opt.state_tensors();
        let m: Vec<f32> = state[0].1.flatten_all().unwrap().to_vec1().unwrap();
        assert!(
            (m[0] - 0.1 * 0.6).abs() < 1e-5 && (m[1] - 0.1 * 0.8).abs() < 1e-5,
            "{m:?}"
        );
    }

    #[test]
    fn warmup_ramps_the_learning_rate() {
        let w = var(&[0.0], &[1]);
        let cfg = AdamWConfig {
            lr: 1.0,
            warmup_steps: 4,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], cfg).unwrap();
        let mut lrs = vec![];
        for _ in 0..6 {
            let loss = w.as_tensor().sum_all().unwrap();
            lrs.push(opt.backward_step(&loss).unwrap().lr);
        }
        assert_eq!(lrs, [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]);
    }

    /// A loss whose gradient changes in size from step to step, so Adam's moments matter.
    fn changing_loss(w: &Var, i: usize) -> Tensor {
        let shifted = (w.as_tensor() - i as f64).unwrap();
        (shifted.sqr().unwrap().sum_all().unwrap() * (1.0 + i as f64)).unwrap()
    }

    #[test]
    fn restored_state_continues_identically() {
        let run = |split: Option<usize>| -> Vec<f32> {
            let w = var(&[1.0, 2.0], &[1, 2]);
            let mk = |w: &Var| {
                AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default()).unwrap()
            };
            let mut opt = mk(&w);
            for i in 0..6 {
                if split == Some(i) {
                    let state: HashMap<String, Tensor> = opt
                        .state_tensors()
                        .into_iter()
                        .map(|(k, t)| (k, t.copy().unwrap()))
                        .collect();
                    let steps = opt.steps();
                    opt = mk(&w);
                    opt.load_state(&state, steps).unwrap();
                }
                opt.backward_step(&changing_loss(&w, i)).unwrap();
            }
            w.as_tensor().flatten_all().unwrap().to_vec1().unwrap()
        };
        assert_eq!(run(None), run(Some(3)));
        let fresh_restart = {
            // Without the state the trajectory differs: the test can fail.
            let w = var(&[1.0, 2.0], &[1, 2]);
            let mut opt =
                AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default()).unwrap();
            for i in 0..6 {
                if i == 3 {
                    opt =
                        AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default()).unwrap();
                }
                opt.backward_step(&changing_loss(&w, i)).unwrap();
            }
            w.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_ne!(run(None), fresh_restart);
    }
}
