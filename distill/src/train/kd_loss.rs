//! The student loss of a distillation rollout (Sec. 4.1–4.3), accumulated decision by decision.
//!
//! Every decision of a rollout adds, for the learner, its MAKD terms against its partner (the
//! teacher in S2/S4, the other model in S3), each sample weighted by the partner's MKTD γ, and
//! its cross-entropy against the expert action. At the end the sums become means over the
//! batch's episodes (`loss_mean_over = "episodes"`, DUET's and VLN-MAGIC's division by the
//! batch size) or over decisions — the text ability, whose encoding is made once per episode,
//! over episodes either way — and
//! [`crate::kd::combine`] weighs them with λ and α. With MKRW drawn per decision
//! ([`crate::kd::MkrwDraw::PerDecision`]) each decision's terms are weighted by that decision's λ
//! as they are added, and `combine` gets λ = 1.

use candle::{Result, Tensor};

use super::loss::cross_entropy_sum;
use crate::kd::{makd_losses, mktd_gamma, KdConfig, KdProjections};
use crate::model::{Ability, StepOutput};
use icod_api::spec::LossMean;

/// Running sums of one learner over one rollout.
pub struct KdAccumulator<'a> {
    cfg: &'a KdConfig,
    /// The same config without the text ability: text is distilled at the first decision only.
    cfg_after_first: KdConfig,
    proj: &'a KdProjections,
    /// λ of each decision over all five abilities ([`Ability::ALL`] order), when MKRW draws
    /// per decision.
    decision_lambda: Option<&'a [[f32; 5]]>,
    abilities: Vec<(Ability, Option<Tensor>, usize)>,
    ce: Option<Tensor>,
    decisions: usize,
    episodes: usize,
    gamma_sum: f64,
    mean_over: LossMean,
}

/// A finished rollout's means (or one shard's share of them, [`RolloutSums::share`]).
#[derive(Clone)]
pub struct RolloutLoss {
    /// Per enabled ability, mean_n(γ_n·L_{i,n}) as a scalar with gradient (λ_{t,i}·γ_n·L_{i,n}
    /// with per-decision weights).
    pub abilities: Vec<(Ability, Tensor)>,
    /// The cross-entropy summed over decisions, over episodes or decisions (`mean_over`).
    pub ce: Tensor,
    /// Mean γ over decisions.
    pub mean_gamma: f64,
}

impl RolloutLoss {
    /// The sum of two shards' shares of one rollout (their `mean_gamma` is the whole's).
    pub fn plus(&self, other: &RolloutLoss) -> Result<RolloutLoss> {
        let abilities = self
            .abilities
            .iter()
            .zip(&other.abilities)
            .map(|((a, x), (_, y))| Ok((*a, (x + y)?)))
            .collect::<Result<_>>()?;
        Ok(RolloutLoss {
            abilities,
            ce: (&self.ce + &other.ce)?,
            mean_gamma: self.mean_gamma,
        })
    }
}

fn add(acc: &mut Option<Tensor>, t: Tensor) -> Result<()> {
    *acc = Some(match acc.take() {
        Some(a) => (a + t)?,
        None => t,
    });
    Ok(())
}

impl<'a> KdAccumulator<'a> {
    /// `decision_lambda`: per decision t, λ_t over all five abilities (MKRW drawn per
    /// decision), `None` when λ is applied to the means afterwards.
    pub fn new(
        cfg: &'a KdConfig,
        proj: &'a KdProjections,
        decision_lambda: Option<&'a [[f32; 5]]>,
        mean_over: LossMean,
    ) -> Self {
        let mut cfg_after_first = cfg.clone();
        cfg_after_first.abilities.text = false;
        KdAccumulator {
            cfg,
            cfg_after_first,
            proj,
            decision_lambda,
            abilities: cfg
                .enabled_abilities()
                .into_iter()
                .map(|a| (a, None, 0))
                .collect(),
            ce: None,
            decisions: 0,
            episodes: 0,
            gamma_sum: 0.0,
            mean_over,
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
        let lambda = match self.decision_lambda {
            Some(rows) => Some(rows.get(t).ok_or_else(|| {
                candle::Error::Msg(format!("no MKRW weights drawn for decision {t}"))
            })?),
            None => None,
        };
        for (ability, loss) in makd_losses(cfg, &me.knowledge, &partner.knowledge, self.proj)? {
            let slot = self
                .abilities
                .iter_mut()
                .find(|(x, _, _)| *x == ability)
                .expect("makd_losses returns enabled abilities only");
            let mut term = (loss * &gamma)?.sum_all()?;
            if let Some(row) = lambda {
                term = (term * row[ability.index()] as f64)?;
            }
            add(&mut slot.1, term)?;
            slot.2 += a;
        }
        add(&mut self.ce, cross_entropy_sum(&me.logits, targets)?)?;
        self.decisions += a;
        if t == 0 {
            self.episodes += a;
        }
        self.gamma_sum += gamma.sum_all()?.to_scalar::<f32>()? as f64;
        Ok(())
    }

    /// The means; `None` when the rollout made no decision.
    pub fn finish(self) -> Result<Option<RolloutLoss>> {
        let sums = self.into_sums();
        sums.share(&RolloutCounts::of([&sums]))
    }

    /// The running sums as they stand, to be combined with other shards' of the same rollout.
    pub fn into_sums(self) -> RolloutSums {
        RolloutSums {
            abilities: self.abilities,
            ce: self.ce,
            decisions: self.decisions,
            episodes: self.episodes,
            gamma_sum: self.gamma_sum,
            mean_over: self.mean_over,
        }
    }
}

/// One shard's sums over its part of a rollout's batch.
pub struct RolloutSums {
    abilities: Vec<(Ability, Option<Tensor>, usize)>,
    ce: Option<Tensor>,
    decisions: usize,
    episodes: usize,
    gamma_sum: f64,
    mean_over: LossMean,
}

/// The counts of a whole rollout over all its shards: what its means divide by.
pub struct RolloutCounts {
    abilities: Vec<usize>,
    decisions: usize,
    episodes: usize,
    gamma_sum: f64,
}

impl RolloutCounts {
    /// The counts of the rollout whose shards are `parts` (all of one learner's accumulators).
    pub fn of<'s>(parts: impl IntoIterator<Item = &'s RolloutSums>) -> Self {
        let mut whole = RolloutCounts {
            abilities: Vec::new(),
            decisions: 0,
            episodes: 0,
            gamma_sum: 0.0,
        };
        for part in parts {
            whole.abilities.resize(part.abilities.len(), 0);
            for (slot, (_, _, n)) in whole.abilities.iter_mut().zip(&part.abilities) {
                *slot += n;
            }
            whole.decisions += part.decisions;
            whole.episodes += part.episodes;
            whole.gamma_sum += part.gamma_sum;
        }
        whole
    }
}

impl RolloutSums {
    /// This shard's share of the whole rollout's means: its sums over the whole's counts, so
    /// that the shares of all shards add up to the means (every term of the student loss is
    /// linear in them). `None` when the shard made no decision. `mean_gamma` is the whole's.
    pub fn share(&self, whole: &RolloutCounts) -> Result<Option<RolloutLoss>> {
        let Some(ce) = &self.ce else {
            return Ok(None);
        };
        // Per episode, every term is divided by the batch's episodes; per decision, by the
        // decisions it was added at (text: the episodes, as it is added once per episode).
        let divisor = |count: usize| match self.mean_over {
            LossMean::Episodes => whole.episodes.max(1) as f64,
            LossMean::Decisions => count.max(1) as f64,
        };
        let mut abilities = Vec::with_capacity(self.abilities.len());
        for ((ability, sum, _), count) in self.abilities.iter().zip(&whole.abilities) {
            // N.B. a shard without a term another shard has adds nothing to its mean, but
            // keeps its place, so every share lists the same abilities.
            let share = match sum {
                Some(sum) => (sum / divisor(*count))?,
                None if *count > 0 => ce.zeros_like()?,
                None => continue,
            };
            abilities.push((*ability, share));
        }
        let n = whole.decisions.max(1) as f64;
        Ok(Some(RolloutLoss {
            abilities,
            ce: (ce / divisor(whole.decisions))?,
            mean_gamma: whole.gamma_sum / n,
        }))
    }
}

#[cfg(test)]
mod tests {
    use candle::{Device, Tensor};

    use super::*;
    use crate::model::{AbilityKnowledge, DecisionKnowledge, MetaKnowledge};

    /// The projections of a config without feature KD: none.
    fn no_projections() -> KdProjections {
        KdProjections::new(
            candle_nn::VarBuilder::zeros(candle::DType::F32, &Device::Cpu),
            &[],
            4,
            4,
        )
        .unwrap()
    }

    fn t(v: &[f32], shape: &[usize]) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
    }

    /// A step of `a` rows: every encoder shows attention `attn` (`[2, 2]`, one head, two real
    /// tokens), the decision `logits` over two valid candidates.
    fn output(a: usize, attn: [f32; 4], logits: [f32; 2]) -> StepOutput {
        let attn: Vec<f32> = (0..a).flat_map(|_| attn).collect();
        let enc = AbilityKnowledge {
            pooled: None,
            hidden: Tensor::zeros((a, 2, 4), candle::DType::F32, &Device::Cpu).unwrap(),
            attn: t(&attn, &[a, 1, 2, 2]),
            cross_attn: None,
            mask: Tensor::ones((a, 2), candle::DType::U8, &Device::Cpu).unwrap(),
        };
        let logits_v: Vec<f32> = (0..a).flat_map(|_| logits).collect();
        let logits = t(&logits_v, &[a, 2]);
        let mask = Tensor::ones((a, 2), candle::DType::U8, &Device::Cpu).unwrap();
        StepOutput {
            logits: logits.clone(),
            mask: mask.clone(),
            new_mem: Tensor::zeros((a, 4), candle::DType::F32, &Device::Cpu).unwrap(),
            knowledge: MetaKnowledge {
                text: enc.clone(),
                visual: enc.clone(),
                local: enc.clone(),
                global: enc,
                decision: DecisionKnowledge {
                    logits,
                    mask,
                    fuse_weight: Tensor::zeros((a, 1), candle::DType::F32, &Device::Cpu).unwrap(),
                },
            },
        }
    }

    fn scalar(x: &Tensor) -> f64 {
        x.to_scalar::<f32>().unwrap() as f64
    }

    /// Text at the first decision only, the other abilities and CE over every decision, each
    /// sample weighted by the partner's γ — against values worked out by hand.
    #[test]
    fn means_over_decisions_text_once_and_gamma_weighted() {
        let mut cfg = KdConfig::default();
        cfg.abilities.visual = false;
        cfg.abilities.local = false;
        cfg.abilities.global = false;
        cfg.kinds.feat = false;
        cfg.tau = 1.0;
        let proj = no_projections();
        let eye = [1.0, 0.0, 0.0, 1.0];
        let half = [0.5; 4];
        let ln3 = 3f32.ln();
        // Teacher p = (3/4, 1/4), student p = (1/2, 1/2); the expert action is candidate 0.
        let me0 = output(2, eye, [0.0, 0.0]);
        let partner0 = output(2, half, [ln3, 0.0]);
        // At the second decision the text attention differs wildly: it must not count.
        let me1 = output(1, [1.0, 0.0, 1.0, 0.0], [0.0, 0.0]);
        let partner1 = output(1, [0.0, 1.0, 0.0, 1.0], [ln3, 0.0]);
        let targets0 = Tensor::new(&[0u32, 0], &Device::Cpu).unwrap();
        let targets1 = Tensor::new(&[0u32], &Device::Cpu).unwrap();
        for beta in [0.0, 0.7] {
            cfg.beta = beta;
            let mut acc = KdAccumulator::new(&cfg, &proj, None, LossMean::Decisions);
            acc.add_step(0, &me0, &partner0, &targets0).unwrap();
            acc.add_step(1, &me1, &partner1, &targets1).unwrap();
            let r = acc.finish().unwrap().unwrap();
            // γ = exp(−β·(−ln 3/4)).
            let gamma = (-beta * -(0.75f64.ln())).exp();
            // L_attn: four squared differences of 1/4, summed, over one head.
            let text = gamma;
            // KL((3/4, 1/4) ‖ (1/2, 1/2)) = 3/4·ln(3/2) + 1/4·ln(1/2).
            let kl = (0.75 * 1.5f64.ln() + 0.25 * 0.5f64.ln()) * gamma;
            let got: Vec<(Ability, f64)> =
                r.abilities.iter().map(|(a, x)| (*a, scalar(x))).collect();
            assert_eq!(got.len(), 2);
            assert_eq!(got[0].0, Ability::Text);
            assert!(
                (got[0].1 - text).abs() < 1e-6,
                "β {beta}: text {got:?} vs {text}"
            );
            assert_eq!(got[1].0, Ability::Decision);
            assert!(
                (got[1].1 - kl).abs() < 1e-6,
                "β {beta}: decision {got:?} vs {kl}"
            );
            assert!((scalar(&r.ce) - 2f64.ln()).abs() < 1e-6);
            assert!((r.mean_gamma - gamma).abs() < 1e-6);
        }
        // No decision, no loss.
        assert!(KdAccumulator::new(&cfg, &proj, None, LossMean::Decisions)
            .finish()
            .unwrap()
            .is_none());
    }

    /// Text and decision KD only (no features, τ = 1, β = 0 so γ = 1), and two decisions: two
    /// episodes at t = 0 (student attention the identity against a uniform teacher: L_attn
    /// 1.0 summed; student logits (0, 0) against the teacher's (ln 3, 0)), one left at t = 1.
    fn two_decisions() -> (
        KdConfig,
        KdProjections,
        [(StepOutput, StepOutput, Tensor); 2],
    ) {
        let mut cfg = KdConfig::default();
        cfg.abilities.visual = false;
        cfg.abilities.local = false;
        cfg.abilities.global = false;
        cfg.kinds.feat = false;
        cfg.tau = 1.0;
        cfg.beta = 0.0;
        let proj = no_projections();
        let ln3 = 3f32.ln();
        let (me0, partner0) = (
            output(2, [1.0, 0.0, 0.0, 1.0], [0.0, 0.0]),
            output(2, [0.5; 4], [ln3, 0.0]),
        );
        let (me1, partner1) = (
            output(1, [1.0, 0.0, 1.0, 0.0], [0.0, 0.0]),
            output(1, [0.0, 1.0, 0.0, 1.0], [ln3, 0.0]),
        );
        let targets0 = Tensor::new(&[0u32, 0], &Device::Cpu).unwrap();
        let targets1 = Tensor::new(&[0u32], &Device::Cpu).unwrap();
        (
            cfg,
            proj,
            [(me0, partner0, targets0), (me1, partner1, targets1)],
        )
    }

    /// Summed over each episode's decisions and averaged over the batch's episodes (2 here,
    /// with 3 decisions): the decision KL 3·KL/2 and CE 3·ln 2/2 where the per-decision means
    /// are KL and ln 2; the text term, added once per episode, is the same either way.
    #[test]
    fn per_episode_means_divide_the_decisions_sums_by_the_episodes() {
        let (cfg, proj, [(me0, partner0, targets0), (me1, partner1, targets1)]) = two_decisions();
        let kl = 0.75 * 1.5f64.ln() + 0.25 * 0.5f64.ln();
        let ln2 = 2f64.ln();
        for (mean_over, per) in [(LossMean::Episodes, 1.5), (LossMean::Decisions, 1.0)] {
            let mut acc = KdAccumulator::new(&cfg, &proj, None, mean_over);
            acc.add_step(0, &me0, &partner0, &targets0).unwrap();
            acc.add_step(1, &me1, &partner1, &targets1).unwrap();
            let r = acc.finish().unwrap().unwrap();
            let got: Vec<f64> = r.abilities.iter().map(|(_, x)| scalar(x)).collect();
            assert!((got[0] - 1.0).abs() < 1e-6, "{mean_over:?}: text {got:?}");
            assert!((got[1] - per * kl).abs() < 1e-6, "{mean_over:?}: {got:?}");
            assert!((scalar(&r.ce) - per * ln2).abs() < 1e-6, "{mean_over:?}");
            assert!(
                (r.mean_gamma - 1.0).abs() < 1e-9,
                "γ stays a mean per decision"
            );
        }
    }

    /// MKRW per decision: each decision's terms take that decision's λ (drawn over all five
    /// abilities, so a disabled ability's weight is simply unused, never renormalised away).
    /// Text (first decision only): 2 rows × L_attn 1.0 × λ_0 = 2 → 4 / 2 = 2. Decision: 2 rows
    /// × KL × 0.5 at t = 0 and 1 row × KL × 3 at t = 1 → 4·KL / 3 rows.
    #[test]
    fn per_decision_lambda_weighs_each_decision_before_the_mean() {
        let (cfg, proj, [(me0, partner0, targets0), (me1, partner1, targets1)]) = two_decisions();
        let table = [[2.0, 9.0, 9.0, 9.0, 0.5], [7.0, 9.0, 9.0, 9.0, 3.0]];
        let kl = 0.75 * 1.5f64.ln() + 0.25 * 0.5f64.ln();
        for (lambda, text, decision) in [(Some(&table[..]), 2.0, 4.0 * kl / 3.0), (None, 1.0, kl)] {
            let mut acc = KdAccumulator::new(&cfg, &proj, lambda, LossMean::Decisions);
            acc.add_step(0, &me0, &partner0, &targets0).unwrap();
            acc.add_step(1, &me1, &partner1, &targets1).unwrap();
            let r = acc.finish().unwrap().unwrap();
            let got: Vec<f64> = r.abilities.iter().map(|(_, x)| scalar(x)).collect();
            assert!((got[0] - text).abs() < 1e-6, "{got:?} vs text {text}");
            assert!(
                (got[1] - decision).abs() < 1e-6,
                "{got:?} vs decision {decision}"
            );
        }
        // A decision without drawn weights is an error, not a silent λ = 1.
        let mut acc = KdAccumulator::new(&cfg, &proj, Some(&table[..1]), LossMean::Decisions);
        assert!(acc.add_step(1, &me1, &partner1, &targets1).is_err());
    }

    /// Two shards' shares add up to the means of the whole rollout: each term over the whole
    /// batch's count, γ's mean the whole's.
    #[test]
    fn shard_shares_add_up_to_the_whole_means() {
        let mut cfg = KdConfig::default();
        cfg.abilities.visual = false;
        cfg.kinds.feat = false;
        cfg.beta = 0.7;
        let proj = no_projections();
        let ln3 = 3f32.ln();
        let (me_a, partner_a) = (
            output(2, [1.0, 0.0, 0.0, 1.0], [0.0, 0.0]),
            output(2, [0.5; 4], [ln3, 0.0]),
        );
        let (me_b, partner_b) = (
            output(1, [1.0, 0.0, 1.0, 0.0], [0.2, -0.1]),
            output(1, [0.0, 1.0, 0.0, 1.0], [0.0, ln3]),
        );
        let (targets_a, targets_b) = (
            Tensor::new(&[0u32, 1], &Device::Cpu).unwrap(),
            Tensor::new(&[0u32], &Device::Cpu).unwrap(),
        );
        let mut whole = KdAccumulator::new(&cfg, &proj, None, LossMean::Decisions);
        whole.add_step(0, &me_a, &partner_a, &targets_a).unwrap();
        whole.add_step(0, &me_b, &partner_b, &targets_b).unwrap();
        let whole = whole.finish().unwrap().unwrap();
        let mut a = KdAccumulator::new(&cfg, &proj, None, LossMean::Decisions);
        a.add_step(0, &me_a, &partner_a, &targets_a).unwrap();
        let mut b = KdAccumulator::new(&cfg, &proj, None, LossMean::Decisions);
        b.add_step(0, &me_b, &partner_b, &targets_b).unwrap();
        let (a, b) = (a.into_sums(), b.into_sums());
        let counts = RolloutCounts::of([&a, &b]);
        let (a, b) = (
            a.share(&counts).unwrap().unwrap(),
            b.share(&counts).unwrap().unwrap(),
        );
        assert_eq!(whole.abilities.len(), 4);
        for ((w, x), y) in whole.abilities.iter().zip(&a.abilities).zip(&b.abilities) {
            assert_eq!((w.0, x.0), (y.0, y.0));
            let (w, sum) = (scalar(&w.1), scalar(&x.1) + scalar(&y.1));
            assert!((w - sum).abs() < 1e-6, "{:?}: {w} vs {sum}", x.0);
        }
        let ce = scalar(&a.ce) + scalar(&b.ce);
        assert!((scalar(&whole.ce) - ce).abs() < 1e-6);
        assert!((whole.mean_gamma - a.mean_gamma).abs() < 1e-9);
        assert!((whole.mean_gamma - b.mean_gamma).abs() < 1e-9);
    }
}
