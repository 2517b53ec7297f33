//! The student loss of a distillation rollout (Sec. 4.1–4.3), accumulated decision by decision.
//!
//! Every decision of a rollout adds, for the learner, its MAKD terms against its partner (the
//! teacher in S2/S4, the other model in S3), each sample weighted by the partner's MKTD γ, and
//! its cross-entropy against the expert action. At the end the sums become means over
//! decisions — the text ability, whose encoding is made once per episode, over episodes — and
//! [`crate::kd::combine`] weighs them with λ and α.

use candle::{Result, Tensor};

use super::s1::cross_entropy_sum;
use crate::kd::{makd_losses, mktd_gamma, KdConfig, KdProjections};
use crate::model::{Ability, StepOutput};

/// Running sums of one learner over one rollout.
pub struct KdAccumulator<'a> {
    cfg: &'a KdConfig,
    /// The same config without the text ability: text is distilled at the first decision only.
    cfg_after_first: KdConfig,
    proj: &'a KdProjections,
    abilities: Vec<(Ability, Option<Tensor>, usize)>,
    ce: Option<Tensor>,
    decisions: usize,
    gamma_sum: f64,
}

/// A finished rollout's means.
pub struct RolloutLoss {
    /// Per enabled ability, mean_n(γ_n·L_{i,n}) as a scalar with gradient.
    pub abilities: Vec<(Ability, Tensor)>,
    /// Mean cross-entropy over decisions.
    pub ce: Tensor,
    /// Mean γ over decisions.
    pub mean_gamma: f64,
}

fn add(acc: &mut Option<Tensor>, t: Tensor) -> Result<()> {
    *acc = Some(match acc.take() {
        Some(a) => (a + t)?,
        None => t,
    });
    Ok(())
}

impl<'a> KdAccumulator<'a> {
    pub fn new(cfg: &'a KdConfig, proj: &'a KdProjections) -> Self {
        let mut cfg_after_first = cfg.clone();
        cfg_after_first.abilities.text = false;
        KdAccumulator {
            cfg,
            cfg_after_first,
            proj,
            abilities: cfg
                .enabled_abilities()
                .into_iter()
                .map(|a| (a, None, 0))
                .collect(),
            ce: None,
            decisions: 0,
            gamma_sum: 0.0,
        }
    }

    /// Adds decision `t`: `me` learns from `partner` (whose outputs are detached inside the
    /// losses); `targets` `[A]` are the expert actions.
    pub fn add_step(
        &mut self,
        t: usize,
        me: &StepOutput,
        partner: &StepOutput,
        targets: &Tensor,
    ) -> Result<()> {
        let a = targets.dim(0)?;
        let gamma = mktd_gamma(&partner.logits, targets, self.cfg.beta)?;
        let cfg = if t == 0 {
            self.cfg
        } else {
            &self.cfg_after_first
        };
        for (ability, loss) in makd_losses(cfg, &me.knowledge, &partner.knowledge, self.proj)? {
            let slot = self
                .abilities
                .iter_mut()
                .find(|(x, _, _)| *x == ability)
                .expect("makd_losses returns enabled abilities only");
            add(&mut slot.1, (loss * &gamma)?.sum_all()?)?;
            slot.2 += a;
        }
        add(&mut self.ce, cross_entropy_sum(&me.logits, targets)?)?;
        self.decisions += a;
        self.gamma_sum += gamma.sum_all()?.to_scalar::<f32>()? as f64;
        Ok(())
    }

    /// The means; `None` when the rollout made no decision.
    pub fn finish(self) -> Result<Option<RolloutLoss>> {
        let Some(ce) = self.ce else {
            return Ok(None);
        };
        let n = self.decisions.max(1) as f64;
        let mut abilities = Vec::with_capacity(self.abilities.len());
        for (ability, sum, count) in self.abilities {
            if let Some(sum) = sum {
                abilities.push((ability, (sum / count.max(1) as f64)?));
            }
        }
        Ok(Some(RolloutLoss {
            abilities,
            ce: (ce / n)?,
            mean_gamma: self.gamma_sum / n,
        }))
    }
}
