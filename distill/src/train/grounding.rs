//! Grounding pre-training: teaching the cross-modal encoders which words a view answers to,
//! before imitation learning starts.
//!
//! The paper's teachers start from DUET's pre-trained weights (Sec. 5.1; DUET pre-trains with
//! MLM, SAP and MRC for 200k iterations), so their cross-attention already looks from a view to
//! the words that describe it. From scratch it does not: S1's action loss reaches the queries
//! and keys of the cross-attention only through attention that starts uniform, and measured on
//! the demo houses the candidate views' attention stayed uniform (entropy 3.69 against 3.74)
//! while the agent memorised training paths instead. This phase gives those queries and keys a
//! direct signal, at a fraction of a rollout's cost.
//!
//! For a batch of episodes it takes every step of each reference path — the panorama at the
//! step and the view facing the next viewpoint — and scores that view against every
//! instruction of the batch through the first cross-attention layer of the local encoder (as a
//! navigable view) and of the global encoder (as the frontier node that view shows): the
//! log-sum-exp over an instruction's words of the pre-softmax attention scores, averaged over
//! heads. The loss is cross-entropy picking the view's own instruction among the batch's
//! (InfoNCE); instructions of the same path are not counted as wrong answers. Only the
//! instruction and the reference path are used, so it runs on any R2R-format dataset.

use candle::backprop::GradStore;
use candle::{DType, Device, Result, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::rollout::{features_of, text_batch, view_angles};
use super::shards::{parallel_map, shard_seeds, split, sum_grads};
use crate::env::graph::{direction, VIEWS};
use crate::env::{Dataset, Episode};
use crate::model::{Agent, PanoInput, MASKED_LOGIT};

/// One view of a reference path: the episode, the viewpoint and the agent's heading there, and
/// the view facing the next viewpoint of the path.
struct PathView<'a> {
    episode: usize,
    viewpoint: &'a str,
    heading: f64,
    view: usize,
    step: u32,
}

/// The loss of one batch and how often the view's own instruction scored highest.
pub struct GroundingLoss {
    pub loss: Tensor,
    /// Fraction of views whose own instruction got the highest local score.
    pub accuracy: f64,
    /// Views scored.
    pub views: usize,
}

fn path_views<'a>(dataset: &'a Dataset, episodes: &[&'a Episode]) -> Result<Vec<PathView<'a>>> {
    let mut out = Vec::new();
    for (b, e) in episodes.iter().enumerate() {
        let graph = dataset
            .graph(&e.scan)
            .ok_or_else(|| candle::Error::Msg(format!("no graph for scan {}", e.scan)))?;
        let mut heading = e.heading;
        for (t, pair) in e.path.windows(2).enumerate() {
            let (Some(at), Some(next)) = (graph.node(&pair[0]), graph.node(&pair[1])) else {
                continue;
            };
            let Some(nb) = graph.neighbours(at).iter().find(|nb| nb.node == next) else {
                // Not an edge of the graph: the path jumps here; nothing to show.
                continue;
            };
            out.push(PathView {
                episode: b,
                viewpoint: &graph.viewpoint(at).id,
                heading,
                view: nb.view_index,
                step: t as u32,
            });
            heading = direction(graph.viewpoint(at).position, graph.viewpoint(next).position).0;
        }
    }
    Ok(out)
}

/// Summed cross-entropy of `scores [S, B]` against `targets`, with `bias [S, B]` removing the
/// other instructions of each view's path.
fn info_nce_sum(scores: &Tensor, bias: &Tensor, targets: &Tensor) -> Result<Tensor> {
    super::s1::cross_entropy_sum(&(scores + bias)?, targets)
}

/// One shard's share of a batch's loss.
struct Part {
    /// This shard's views' cross-entropy, divided by the batch's view count.
    loss: Tensor,
    hits: usize,
}

/// The batch's loss in one part per shard of its views: each shard encodes its views'
/// panoramas on its own thread (the instructions are encoded once, shared), and the parts sum
/// to the loss.
fn grounding_parts(
    agent: &Agent,
    dataset: &Dataset,
    episodes: &[&Episode],
    shards: usize,
    train: bool,
    rng: &mut ChaCha8Rng,
) -> Result<(Vec<Part>, usize)> {
    let dev = Device::Cpu;
    let features = features_of(dataset)?;
    let views = path_views(dataset, episodes)?;
    if views.is_empty() {
        candle::bail!("no reference path of the batch has a step");
    }
    let total = views.len();
    let b = episodes.len();
    let feat_dim = features.dim();
    let hidden = agent.config().hidden;
    let (ids, mask) = text_batch(episodes, false, agent.config().max_text_len, &dev)?;
    let text = agent.encode_text(&ids, &mask, train, rng)?;
    let chunks = split(&views, shards);
    let jobs: Vec<(&[PathView], u64)> = chunks
        .iter()
        .copied()
        .zip(shard_seeds(rng, chunks.len()))
        .collect();
    let parts = parallel_map(&jobs, |_, &(views, seed)| -> Result<Part> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let s = views.len();
        let mut feats = Vec::with_capacity(s * VIEWS * feat_dim);
        let mut pano_angles: Vec<f32> = Vec::with_capacity(s * VIEWS * 4);
        let mut picked_angles: Vec<f32> = Vec::with_capacity(s * 4);
        let mut rows = Vec::with_capacity(s);
        let mut targets = Vec::with_capacity(s);
        let mut bias = vec![0f32; s * b];
        for (i, v) in views.iter().enumerate() {
            let e = episodes[v.episode];
            feats.extend_from_slice(
                features
                    .get(&e.scan, v.viewpoint)
                    .map_err(candle::Error::wrap)?,
            );
            let angles = view_angles(v.heading);
            pano_angles.extend(angles.iter().flatten());
            picked_angles.extend_from_slice(&angles[v.view]);
            rows.push((i * VIEWS + v.view) as u32);
            targets.push(v.episode as u32);
            for (j, other) in episodes.iter().enumerate() {
                if j != v.episode && other.path_id == e.path_id && other.scan == e.scan {
                    bias[i * b + j] = MASKED_LOGIT;
                }
            }
        }
        let pano_in = PanoInput {
            feats: Tensor::from_vec(feats, (s, VIEWS, feat_dim), &dev)?,
            angles: Tensor::from_vec(pano_angles, (s, VIEWS, 4), &dev)?,
            mask: Tensor::ones((s, VIEWS), DType::U8, &dev)?,
        };
        let pano = agent.encode_panorama(&pano_in, train, &mut rng)?;
        let picked = pano
            .embeds
            .reshape((s * VIEWS, hidden))?
            .index_select(&Tensor::from_vec(rows, s, &dev)?, 0)?;
        let angles = Tensor::from_vec(picked_angles, (s, 4), &dev)?;
        let steps = Tensor::from_vec(views.iter().map(|v| v.step).collect::<Vec<_>>(), s, &dev)?;
        let scores = agent.grounding_scores(&text, &picked, &angles, &steps)?;
        let bias = Tensor::from_vec(bias, (s, b), &dev)?;
        let targets_t = Tensor::from_vec(targets.clone(), s, &dev)?;
        // The mean of the two encoders' losses, over all the batch's views.
        let loss = ((info_nce_sum(&scores.local, &bias, &targets_t)?
            + info_nce_sum(&scores.global, &bias, &targets_t)?)?
            * (0.5 / total as f64))?;
        let best = (&scores.local + &bias)?.argmax(1)?.to_vec1::<u32>()?;
        let hits = best.iter().zip(&targets).filter(|(a, t)| a == t).count();
        Ok(Part { loss, hits })
    })
    .into_iter()
    .collect::<Result<Vec<_>>>()?;
    Ok((parts, total))
}

/// The grounding loss of one batch (the mean of the local and the global encoder's), as one
/// differentiable tensor.
pub fn grounding_loss(
    agent: &Agent,
    dataset: &Dataset,
    episodes: &[&Episode],
    train: bool,
    rng: &mut ChaCha8Rng,
) -> Result<GroundingLoss> {
    let (parts, views) = grounding_parts(agent, dataset, episodes, 1, train, rng)?;
    let hits: usize = parts.iter().map(|p| p.hits).sum();
    let mut parts = parts.into_iter().map(|p| p.loss);
    let first = parts.next().expect("at least one part");
    let loss = parts.try_fold(first, |acc, p| acc + p)?;
    Ok(GroundingLoss {
        loss,
        accuracy: hits as f64 / views as f64,
        views,
    })
}

/// One step's worth of grounding: the gradient of the batch's loss, computed in `shards` parts
/// on as many threads, with the loss and accuracy to report.
pub struct GroundingStep {
    pub grads: GradStore,
    pub loss: f64,
    pub accuracy: f64,
}

pub fn grounding_grads(
    agent: &Agent,
    vars: &[Var],
    dataset: &Dataset,
    episodes: &[&Episode],
    shards: usize,
    rng: &mut ChaCha8Rng,
) -> Result<GroundingStep> {
    let (parts, views) = grounding_parts(agent, dataset, episodes, shards, true, rng)?;
    let hits: usize = parts.iter().map(|p| p.hits).sum();
    let mut loss = 0f64;
    for p in &parts {
        loss += p.loss.to_scalar::<f32>()? as f64;
    }
    let stores = parallel_map(&parts, |_, p| p.loss.backward())
        .into_iter()
        .collect::<Result<Vec<_>>>()?;
    Ok(GroundingStep {
        grads: sum_grads(stores, vars)?,
        loss,
        accuracy: hits as f64 / views as f64,
    })
}
