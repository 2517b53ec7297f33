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
use crate::model::{Agent, PanoInput, TextEncoding, MASKED_LOGIT};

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
    super::loss::cross_entropy_sum(&(scores + bias)?, targets)
}

/// One chunk's share of a batch's loss.
struct Part {
    /// This chunk's views' cross-entropy, divided by the batch's view count.
    loss: Tensor,
    hits: usize,
}

/// Views whose panoramas are encoded and back-propagated at once in [`grounding_grads`]. The
/// activations of a chunk are what a grounding step holds in memory (with all of a demo
/// batch's ~350 views at once, S1 peaked at 0.84 GB; in chunks of 48, 455 MiB; of 24, 312 MiB;
/// of 16, 279 MiB, under issue 15's 300 MB aim, at ~8 % fewer grounding iterations per second
/// for tiny-l on one thread). The result depends on it (dropout is drawn chunk by chunk), so it
/// is a constant, never a function of the machine.
pub const GROUNDING_CHUNK_VIEWS: usize = 16;

/// What every chunk of a batch shares: the batch, its views, the dataset's features and the
/// encoded instructions.
struct Batch<'a> {
    agent: &'a Agent,
    dataset: &'a Dataset,
    episodes: &'a [&'a Episode],
    views: Vec<PathView<'a>>,
    text: TextEncoding,
}

impl<'a> Batch<'a> {
    /// The batch's reference-path views, and its instructions encoded (with dropout when
    /// `train`).
    fn new(
        agent: &'a Agent,
        dataset: &'a Dataset,
        episodes: &'a [&'a Episode],
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let views = path_views(dataset, episodes)?;
        if views.is_empty() {
            candle::bail!("no reference path of the batch has a step");
        }
        let (ids, mask) = text_batch(episodes, false, agent.config().max_text_len, &Device::Cpu)?;
        let text = agent.encode_text(&ids, &mask, train, rng)?;
        Ok(Batch {
            agent,
            dataset,
            episodes,
            views,
            text,
        })
    }

    /// The loss of `views` (a part of the batch's) against all the batch's instructions in
    /// `text`, scaled by the batch's view count so the parts sum to the batch's loss.
    fn part(
        &self,
        views: &[PathView],
        text: &TextEncoding,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Part> {
        let dev = Device::Cpu;
        let (agent, episodes) = (self.agent, self.episodes);
        let features = features_of(self.dataset)?;
        let (total, b) = (self.views.len(), episodes.len());
        let feat_dim = features.dim();
        let hidden = agent.config().hidden;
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
        let pano = agent.encode_panorama(&pano_in, train, rng)?;
        let picked = pano
            .embeds
            .reshape((s * VIEWS, hidden))?
            .index_select(&Tensor::from_vec(rows, s, &dev)?, 0)?;
        let angles = Tensor::from_vec(picked_angles, (s, 4), &dev)?;
        let steps = Tensor::from_vec(views.iter().map(|v| v.step).collect::<Vec<_>>(), s, &dev)?;
        let scores = agent.grounding_scores(text, &picked, &angles, &steps)?;
        let bias = Tensor::from_vec(bias, (s, b), &dev)?;
        let targets_t = Tensor::from_vec(targets.clone(), s, &dev)?;
        // The mean of the two encoders' losses, over all the batch's views.
        let loss = ((info_nce_sum(&scores.local, &bias, &targets_t)?
            + info_nce_sum(&scores.global, &bias, &targets_t)?)?
            * (0.5 / total as f64))?;
        let best = (&scores.local + &bias)?.argmax(1)?.to_vec1::<u32>()?;
        let hits = best.iter().zip(&targets).filter(|(a, t)| a == t).count();
        Ok(Part { loss, hits })
    }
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
    let batch = Batch::new(agent, dataset, episodes, train, rng)?;
    let part = batch.part(&batch.views, &batch.text, train, rng)?;
    let views = batch.views.len();
    Ok(GroundingLoss {
        loss: part.loss,
        accuracy: part.hits as f64 / views as f64,
        views,
    })
}

/// One step's worth of grounding: the gradient of the batch's loss, computed in `shards` parts
/// on as many threads, each in chunks of [`GROUNDING_CHUNK_VIEWS`], with the loss and accuracy
/// to report.
pub struct GroundingStep {
    pub grads: GradStore,
    pub loss: f64,
    pub accuracy: f64,
}

/// The instructions are encoded once; each chunk back-propagates to a detached copy of their
/// encoding (a variable of its own), and the chunks' gradients there are pushed through the
/// text encoder once at the end, so no chunk's graph outlives its backward pass.
pub fn grounding_grads(
    agent: &Agent,
    vars: &[Var],
    dataset: &Dataset,
    episodes: &[&Episode],
    shards: usize,
    rng: &mut ChaCha8Rng,
) -> Result<GroundingStep> {
    let batch = Batch::new(agent, dataset, episodes, true, rng)?;
    let text_in = Var::from_tensor(&batch.text.hidden.detach())?;
    let text = TextEncoding::new(
        text_in.as_tensor().clone(),
        batch.text.attn.detach(),
        batch.text.mask.clone(),
    );
    let mut accumulated: Vec<Var> = vars.to_vec();
    accumulated.push(text_in.clone());
    let shard_views = split(&batch.views, shards);
    let jobs: Vec<(&[PathView], u64)> = shard_views
        .iter()
        .copied()
        .zip(shard_seeds(rng, shard_views.len()))
        .collect();
    let shard_results = parallel_map(
        &jobs,
        |_, &(views, seed)| -> Result<(GradStore, f64, usize)> {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let (mut grads, mut loss, mut hits) = (None, 0f64, 0);
            for chunk in views.chunks(GROUNDING_CHUNK_VIEWS) {
                let part = batch.part(chunk, &text, true, &mut rng)?;
                loss += part.loss.to_scalar::<f32>()? as f64;
                hits += part.hits;
                let g = part.loss.backward()?;
                grads = Some(match grads {
                    Some(acc) => sum_grads(vec![acc, g], &accumulated)?,
                    None => g,
                });
            }
            Ok((grads.expect("a shard has views"), loss, hits))
        },
    )
    .into_iter()
    .collect::<Result<Vec<_>>>()?;
    let loss: f64 = shard_results.iter().map(|r| r.1).sum();
    let hits: usize = shard_results.iter().map(|r| r.2).sum();
    let stores = shard_results.into_iter().map(|r| r.0).collect();
    let mut grads = sum_grads(stores, &accumulated)?;
    if let Some(upstream) = grads.remove(text_in.as_tensor()) {
        // d(loss)/d(text encoder) = Σ upstream · d(encoding)/d(text encoder).
        let through_text = (&batch.text.hidden * &upstream)?.sum_all()?.backward()?;
        grads = sum_grads(vec![grads, through_text], vars)?;
    }
    Ok(GroundingStep {
        grads,
        loss,
        accuracy: hits as f64 / batch.views.len() as f64,
    })
}
