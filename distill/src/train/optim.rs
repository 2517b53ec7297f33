//! AdamW whose state can be checkpointed, with gradient-norm clipping and linear warmup.
//!
//! candle's `AdamW` keeps its moments private, so a resumed run would restart them from zero
//! and drift from an uninterrupted one; this one exposes them as named tensors. Weight decay
//! is decoupled (Loshchilov & Hutter) and skipped for rank-≤1 variables — biases and norm
//! gains — as BERT-style training does.
//!
//! A step is one pass per variable over its gradient, moments and values, in place
//! (`AdamWUpdate`): composed of candle's ops it made ten temporary tensors per variable and
//! was 7 % of a paper-s training iteration (issue 15). It computes exactly what those ops did,
//! in the same order, so the test can hold it to them bit for bit.

use std::cell::RefCell;
use std::collections::HashMap;

use super::shards::{map_balanced, PARALLEL_ELEMENTS};
use candle::{backprop::GradStore, CpuStorage, InplaceOp2, Layout, Result, Tensor, Var};
pub use icod_api::spec::LrSchedule;

/// Where [`LrSchedule::Cosine`] ends, as a share of the peak rate (VLN-MAGIC: `eta_min =
/// lr * 0.1`).
const COSINE_FLOOR: f64 = 0.1;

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
    /// After the warmup: constant, or a cosine decay to a tenth of `lr` at `total_steps`.
    pub schedule: LrSchedule,
    /// The run's length, where a decaying schedule ends.
    pub total_steps: usize,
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
            schedule: settings.lr_schedule,
            total_steps: settings.iterations,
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
            schedule: LrSchedule::Constant,
            total_steps: 0,
            max_grad_norm: Some(40.0),
        }
    }
}

struct Slot {
    name: String,
    var: Var,
    /// The moments, updated in place; tensors only when a checkpoint asks for them.
    m: Vec<f32>,
    v: Vec<f32>,
    decay: bool,
}

/// AdamW over named variables.
pub struct AdamW {
    cfg: AdamWConfig,
    slots: Vec<Slot>,
    step: usize,
    /// Threads a step may spread its variables over ([`AdamW::with_threads`]).
    threads: usize,
}

/// What one [`AdamW::step_with`] did, for logging.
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
                let n = var.elem_count();
                Ok(Slot {
                    decay: var.rank() > 1,
                    m: vec![0.0; n],
                    v: vec![0.0; n],
                    name,
                    var,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(AdamW {
            cfg,
            slots,
            step: 0,
            threads: 1,
        })
    }

    /// Lets a step update its variables on up to `threads` threads when the model is large
    /// (`shards::PARALLEL_ELEMENTS`): each variable is updated alone and the gradient norm is
    /// summed in variable order, so the result is the same on any number of threads.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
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
        let (lr, w) = (self.cfg.lr, self.cfg.warmup_steps);
        if self.step < w {
            return lr * (self.step + 1) as f64 / w as f64;
        }
        match self.cfg.schedule {
            LrSchedule::Constant => lr,
            LrSchedule::Cosine => {
                // PyTorch's CosineAnnealingLR after the warmup, as VLN-MAGIC's scripts use it:
                // η_min + (η − η_min)·(1 + cos(π·t/T))/2 with η_min = η/10, T = total − warmup.
                let span = self.cfg.total_steps.saturating_sub(w).max(1);
                let t = (self.step - w).min(span) as f64 / span as f64;
                let floor = lr * COSINE_FLOOR;
                floor + (lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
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
        let elements: usize = self.slots.iter().map(|s| s.m.len()).sum();
        let threads = if elements >= PARALLEL_ELEMENTS {
            self.threads
        } else {
            1
        };
        let lr = self.current_lr();
        self.step += 1;
        let t = self.step as i32;
        let mut present: Vec<(&mut Slot, Tensor)> = Vec::with_capacity(self.slots.len());
        for s in self.slots.iter_mut() {
            if let Some(g) = grads.get(s.var.as_tensor()) {
                let g = g.contiguous()?;
                present.push((s, g));
            }
        }
        let elems = |(s, _): &(&mut Slot, Tensor)| s.m.len();
        let squares = map_balanced(&mut present, threads, elems, |(_, g)| sum_of_squares(g));
        // N.B. summed in variable order whatever the threads: the same norm, bit for bit.
        let mut sq = 0f64;
        for s in squares {
            sq += s?;
        }
        let grad_norm = sq.sqrt();
        let scale = match self.cfg.max_grad_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let (decay, eps) = (self.cfg.weight_decay, self.cfg.eps);
        let updated = map_balanced(&mut present, threads, elems, |(s, g)| {
            let update = AdamWUpdate {
                scale,
                beta1: b1,
                beta2: b2,
                bias1: 1.0 - b1.powi(t),
                bias2: 1.0 - b2.powi(t),
                eps,
                lr,
                decay: if s.decay { decay } else { 0.0 },
                moments: RefCell::new((&mut s.m, &mut s.v)),
            };
            s.var.as_tensor().inplace_op2(g, &update)
        });
        updated.into_iter().collect::<Result<Vec<()>>>()?;
        Ok(StepInfo { grad_norm, lr })
    }

    /// The moments as named tensors (`m.{var}`, `v.{var}`), for a resume checkpoint.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(self.slots.len() * 2);
        for s in &self.slots {
            for (prefix, moment) in [("m", &s.m), ("v", &s.v)] {
                let t = Tensor::from_slice(moment, s.var.dims(), s.var.device())
                    .expect("a moment has its variable's element count");
                out.push((format!("{prefix}.{}", s.name), t));
            }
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
                *slot = t.flatten_all()?.to_vec1::<f32>()?;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// Σ g² of a contiguous f32 tensor, accumulated in f64 (in lanes: see
/// [`crate::model::vector_math::sum_of_squares_f64`]).
fn sum_of_squares(g: &Tensor) -> Result<f64> {
    let (storage, layout) = g.storage_and_layout();
    let candle::Storage::Cpu(CpuStorage::F32(data)) = &*storage else {
        candle::bail!("AdamW: gradients must be f32 on the CPU");
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle::bail!("AdamW: a gradient is not contiguous");
    };
    Ok(crate::model::vector_math::sum_of_squares_f64(
        &data[start..end],
    ))
}

/// One AdamW step of one variable, in place: the variable is the destination, the gradient
/// the source, the moments borrowed. Each line is the candle op it replaces — `affine` casts
/// its factors to f32 and computes `x·mul + add`, `/ f64` multiplies by the reciprocal —
/// so the values are those of the composed step.
struct AdamWUpdate<'a> {
    /// The clipping factor (1 = none).
    scale: f64,
    beta1: f64,
    beta2: f64,
    /// 1 − β₁ᵗ and 1 − β₂ᵗ.
    bias1: f64,
    bias2: f64,
    eps: f64,
    lr: f64,
    /// Decoupled weight decay (0 for biases and norm gains).
    decay: f64,
    moments: RefCell<(&'a mut Vec<f32>, &'a mut Vec<f32>)>,
}

impl InplaceOp2 for AdamWUpdate<'_> {
    fn name(&self) -> &'static str {
        "icod-adamw"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        g: &CpuStorage,
        g_l: &Layout,
    ) -> Result<()> {
        let (CpuStorage::F32(value), CpuStorage::F32(grad)) = (dst, g) else {
            candle::bail!("AdamW: f32 variables only");
        };
        let (Some((v0, v1)), Some((g0, g1))) =
            (dst_l.contiguous_offsets(), g_l.contiguous_offsets())
        else {
            candle::bail!("AdamW: variable and gradient must be contiguous");
        };
        let (value, grad) = (&mut value[v0..v1], &grad[g0..g1]);
        let mut moments = self.moments.borrow_mut();
        let (m, v) = &mut *moments;
        if grad.len() != value.len() || m.len() != value.len() {
            candle::bail!(
                "AdamW: gradient of {} elements for {}",
                grad.len(),
                value.len()
            );
        }
        let f = |x: f64| x as f32;
        let scale = f(self.scale);
        let (b1, one_b1) = (f(self.beta1), f(1.0 - self.beta1));
        let (b2, one_b2) = (f(self.beta2), f(1.0 - self.beta2));
        let (inv_bias1, inv_bias2) = (f(1.0 / self.bias1), f(1.0 / self.bias2));
        let eps = f(self.eps);
        let keep = f(1.0 - self.lr * self.decay);
        let lr = f(self.lr);
        let clip = self.scale != 1.0;
        let decay = self.decay > 0.0;
        for (((w, &g), m), v) in value
            .iter_mut()
            .zip(grad)
            .zip(m.iter_mut())
            .zip(v.iter_mut())
        {
            let g = if clip { g * scale + 0.0 } else { g };
            *m = (*m * b1 + 0.0) + (g * one_b1 + 0.0);
            *v = (*v * b2 + 0.0) + ((g * g) * one_b2 + 0.0);
            let m_hat = *m * inv_bias1 + 0.0;
            let v_hat = *v * inv_bias2 + 0.0;
            let update = m_hat / (v_hat.sqrt() * 1.0 + eps);
            let kept = if decay { *w * keep + 0.0 } else { *w };
            *w = kept - (update * lr + 0.0);
        }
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

    /// The step as candle's ops composed it before the fused kernel (and with the norm summed
    /// in f32 by candle), for the test that the kernel computes the same.
    fn composed_step(
        cfg: &AdamWConfig,
        t: i32,
        (w, m, v, decay): &Reference,
        g: &Tensor,
        scale: f64,
    ) -> Reference {
        let (b1, b2) = (cfg.beta1, cfg.beta2);
        let g = if scale != 1.0 {
            (g * scale).unwrap()
        } else {
            g.clone()
        };
        let m = ((m * b1).unwrap() + (&g * (1.0 - b1)).unwrap()).unwrap();
        let v = ((v * b2).unwrap() + (g.sqr().unwrap() * (1.0 - b2)).unwrap()).unwrap();
        let m_hat = (&m / (1.0 - b1.powi(t))).unwrap();
        let v_hat = (&v / (1.0 - b2.powi(t))).unwrap();
        let update = (m_hat / (v_hat.sqrt().unwrap() + cfg.eps).unwrap()).unwrap();
        let mut value = w.clone();
        if *decay && cfg.weight_decay > 0.0 {
            value = (value * (1.0 - cfg.lr * cfg.weight_decay)).unwrap();
        }
        ((value - (update * cfg.lr).unwrap()).unwrap(), m, v, *decay)
    }

    /// A variable's value, moments and whether it decays, as the composed step keeps them.
    type Reference = (Tensor, Tensor, Tensor, bool);

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn the_in_place_step_computes_what_candles_ops_computed() {
        let dev = Device::Cpu;
        let w0 = Tensor::randn(0f32, 1., (7, 5), &dev).unwrap();
        let b0 = Tensor::randn(0f32, 1., 5, &dev).unwrap();
        for max_grad_norm in [None, Some(0.5)] {
            let cfg = AdamWConfig {
                lr: 3e-3,
                weight_decay: 0.1,
                max_grad_norm,
                ..Default::default()
            };
            let (w, b) = (
                Var::from_tensor(&w0).unwrap(),
                Var::from_tensor(&b0).unwrap(),
            );
            let mut opt =
                AdamW::new(vec![("w".into(), w.clone()), ("b".into(), b.clone())], cfg).unwrap();
            let mut reference = [(w0.clone(), true), (b0.clone(), false)].map(|(x, decay)| {
                (
                    x.clone(),
                    x.zeros_like().unwrap(),
                    x.zeros_like().unwrap(),
                    decay,
                )
            });
            for step in 1..=4 {
                // A gradient that is not contiguous (a transpose), as matmul gradients can be.
                let gw = Tensor::randn(0f32, 1., (5, 7), &dev).unwrap().t().unwrap();
                let gb = Tensor::randn(0f32, 1., 5, &dev).unwrap();
                let mut grads = (w.as_tensor().sum_all().unwrap()).backward().unwrap();
                grads.insert(w.as_tensor(), gw.clone());
                grads.insert(b.as_tensor(), gb.clone());
                let info = opt.step_with(&grads).unwrap();
                let sq: f32 = [&gw, &gb]
                    .iter()
                    .map(|g| {
                        g.sqr()
                            .unwrap()
                            .sum_all()
                            .unwrap()
                            .to_scalar::<f32>()
                            .unwrap()
                    })
                    .sum();
                let norm = f64::from(sq).sqrt();
                assert!(
                    (info.grad_norm - norm).abs() <= 1e-6 * norm,
                    "{} vs {norm}",
                    info.grad_norm
                );
                let scale = match max_grad_norm {
                    Some(max) if info.grad_norm > max => max / (info.grad_norm + 1e-6),
                    _ => 1.0,
                };
                for (r, g) in reference.iter_mut().zip([&gw, &gb]) {
                    *r = composed_step(&cfg, step, r, g, scale);
                }
                let state: HashMap<String, Tensor> = opt.state_tensors().into_iter().collect();
                for ((x, m, v, _), (name, var)) in reference.iter().zip([("w", &w), ("b", &b)]) {
                    assert_eq!(values(var.as_tensor()), values(x), "{name} at step {step}");
                    assert_eq!(values(&state[&format!("m.{name}")]), values(m), "m.{name}");
                    assert_eq!(values(&state[&format!("v.{name}")]), values(v), "v.{name}");
                }
            }
        }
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

    /// Warmup over 2 steps, then cosine from 1 to 0.1 over the remaining 4: at t/T = 0, ¼, ½,
    /// ¾ and 1 the rate is 0.1 + 0.45·(1 + cos πt/T).
    #[test]
    fn cosine_decays_to_a_tenth_after_the_warmup() {
        let w = var(&[0.0], &[1]);
        let cfg = AdamWConfig {
            lr: 1.0,
            warmup_steps: 2,
            schedule: LrSchedule::Cosine,
            total_steps: 6,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], cfg).unwrap();
        let mut lrs = vec![];
        for _ in 0..8 {
            let loss = w.as_tensor().sum_all().unwrap();
            lrs.push(opt.backward_step(&loss).unwrap().lr);
        }
        let half_sqrt2 = std::f64::consts::FRAC_1_SQRT_2;
        let want = [
            0.5,
            1.0,
            1.0,
            0.1 + 0.45 * (1.0 + half_sqrt2),
            0.55,
            0.1 + 0.45 * (1.0 - half_sqrt2),
            0.1,
            0.1,
        ];
        for (got, want) in lrs.iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "{lrs:?}");
        }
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

    /// A model above `PARALLEL_ELEMENTS` steps on two threads exactly as on one: the same
    /// gradient norm and the same values, bit for bit.
    #[test]
    fn a_large_step_on_two_threads_is_the_step_on_one() {
        let dev = candle::Device::Cpu;
        let run = |threads: usize| {
            let vars: Vec<(String, Var)> = (0..5)
                .map(|i| {
                    let n = [1 << 21, 3, 1 << 20, 1 << 21, 7][i];
                    let init = Tensor::arange(0f32, n as f32, &dev).unwrap() * 1e-6;
                    (format!("v{i}"), Var::from_tensor(&init.unwrap()).unwrap())
                })
                .collect();
            let loss = vars
                .iter()
                .map(|(_, v)| v.as_tensor().sqr().unwrap().sum_all().unwrap())
                .reduce(|a, b| (a + b).unwrap())
                .unwrap();
            let grads = loss.backward().unwrap();
            let mut opt = AdamW::new(vars.clone(), AdamWConfig::default())
                .unwrap()
                .with_threads(threads);
            let info = opt.step_with(&grads).unwrap();
            let values: Vec<Vec<f32>> = vars
                .iter()
                .map(|(_, v)| v.as_tensor().to_vec1().unwrap())
                .collect();
            (info.grad_norm, values)
        };
        let (norm1, values1) = run(1);
        let (norm2, values2) = run(2);
        assert!(norm1 > 0.0);
        assert_eq!(norm1.to_bits(), norm2.to_bits());
        assert!(values1 == values2, "the updates differ");
    }
}
