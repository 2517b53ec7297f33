//! Meta-knowledge: what each meta-ability module exposes per step for distillation (Sec. 4.1).
//!
//! MAKD compares, per ability, the last layer's attention probabilities (heads truncated to
//! min(H_s, H_t)) and its features (after a student→teacher projection), and for the decision
//! ability the logits over valid candidates. Teacher and student observe the same tokens, so
//! sequence lengths agree; only `heads` and `hidden` differ.

use candle::Tensor;

pub use icod_api::kd::Ability;

/// The last layer of an encoder module.
#[derive(Debug, Clone)]
pub struct AbilityKnowledge {
    /// Output states `[B, T, hidden]`.
    pub hidden: Tensor,
    /// The GAA-pooled state `[B, hidden]`; only for the visual module (the panorama's pooling,
    /// which VLN-MAGIC distils beside the per-view features).
    pub pooled: Option<Tensor>,
    /// Self-attention probabilities of the last layer `[B, heads, T, T]` (before dropout).
    pub attn: Tensor,
    /// Cross-attention to the instruction of the last layer; only for the cross-modal modules
    /// (local, global).
    pub cross_attn: Option<CrossAttention>,
    /// Which of the `T` tokens are real, `[B, T]` u8 (1 = real, 0 = padding). Losses should
    /// ignore padded rows.
    pub mask: Tensor,
}

impl AbilityKnowledge {
    pub fn detach(&self) -> Self {
        Self {
            hidden: self.hidden.detach(),
            pooled: self.pooled.as_ref().map(Tensor::detach),
            attn: self.attn.detach(),
            cross_attn: self.cross_attn.as_ref().map(CrossAttention::detach),
            mask: self.mask.clone(),
        }
    }
}

/// A cross-modal layer's attention from its tokens to the instruction's words.
#[derive(Debug, Clone)]
pub struct CrossAttention {
    /// Probabilities `[B, heads, T, L]` (before dropout).
    pub probs: Tensor,
    /// Which of the `L` words are real, `[B, L]` u8.
    pub text_mask: Tensor,
}

impl CrossAttention {
    pub fn detach(&self) -> Self {
        Self {
            probs: self.probs.detach(),
            text_mask: self.text_mask.clone(),
        }
    }
}

/// The behavioural decision.
#[derive(Debug, Clone)]
pub struct DecisionKnowledge {
    /// Fused logits `[B, N+1]`: index 0 = stop, k = node k−1; invalid candidates hold
    /// [`crate::model::MASKED_LOGIT`].
    pub logits: Tensor,
    /// Valid candidates `[B, N+1]` u8 (stop is always valid).
    pub mask: Tensor,
    /// The fusion weight w of the global logits `[B, 1]` (local gets 1 − w).
    pub fuse_weight: Tensor,
}

impl DecisionKnowledge {
    pub fn detach(&self) -> Self {
        Self {
            logits: self.logits.detach(),
            mask: self.mask.clone(),
            fuse_weight: self.fuse_weight.detach(),
        }
    }
}

/// Everything one step exposes for MAKD, one entry per meta-ability.
#[derive(Debug, Clone)]
pub struct MetaKnowledge {
    /// Text encoder (the episode's encoding, repeated every step): `T = L` tokens.
    pub text: AbilityKnowledge,
    /// Panorama encoder: `T = V` views.
    pub visual: AbilityKnowledge,
    /// Local cross-modal encoder: `T = 2 + V` tokens (\[STOP\], \[MEM\], views).
    pub local: AbilityKnowledge,
    /// Global cross-modal encoder: `T = 2 + N` tokens (\[STOP\], \[MEM\], nodes).
    pub global: AbilityKnowledge,
    pub decision: DecisionKnowledge,
}

impl MetaKnowledge {
    /// The encoder knowledge of `ability`; `None` for [`Ability::Decision`] (see
    /// [`Self::decision`]).
    pub fn encoder(&self, ability: Ability) -> Option<&AbilityKnowledge> {
        match ability {
            Ability::Text => Some(&self.text),
            Ability::Visual => Some(&self.visual),
            Ability::Local => Some(&self.local),
            Ability::Global => Some(&self.global),
            Ability::Decision => None,
        }
    }

    /// A copy cut from the autograd graph, as teacher outputs must be.
    pub fn detach(&self) -> Self {
        Self {
            text: self.text.detach(),
            visual: self.visual.detach(),
            local: self.local.detach(),
            global: self.global.detach(),
            decision: self.decision.detach(),
        }
    }

    /// Every tensor that can carry gradient, for tests and diagnostics.
    pub fn tensors(&self) -> Vec<Tensor> {
        let mut out = Vec::new();
        for k in [&self.text, &self.visual, &self.local, &self.global] {
            out.push(k.hidden.clone());
            out.push(k.attn.clone());
            out.extend(k.pooled.clone());
            if let Some(c) = &k.cross_attn {
                out.push(c.probs.clone());
            }
        }
        out.push(self.decision.logits.clone());
        out.push(self.decision.fuse_weight.clone());
        out
    }
}
