//! Batched navigation rollouts with graph memory (DUET-style topological map).
//!
//! One rollout walks a batch of episodes for up to `max_action_len` decisions. Each decision
//! encodes the current panorama, updates the map (the current node becomes visited and takes
//! the pooled panorama; each neighbour seen becomes or stays a frontier node holding the running
//! mean of the view embeddings that saw it), and asks the agent for logits over stop and the
//! frontier nodes. Choosing a frontier node that is not adjacent moves the agent along the
//! shortest path through the visited part of the map, every viewpoint of which enters the
//! trajectory, as DUET does.
//!
//! Several agents can walk *the same* trajectory: the `leader` chooses the actions, the others
//! observe the same panoramas and the same map, but keep their own node embeddings and \[MEM\].
//! This is how a frozen teacher runs "on the student's own trajectory" in S2/S4 (Sec. 4.4).
//!
//! Episodes end on stop, after `max_action_len` decisions, or when no unvisited node is left.
//! An agent acting by itself (sampling, greedy) then walks back to the visited node where its
//! stop probability was highest, as DUET does; the expert's walk ends where it stops.

use std::f64::consts::PI;

use candle::{DType, Device, Result, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::env::features::FeatureStore;
use crate::env::graph::{HEADINGS, VIEWS};
use crate::env::{Dataset, Episode};
use crate::eval::{Pose, TrajectoryRecord};
use crate::model::{Agent, PanoInput, StepOutput, TextEncoding};

mod map;
use map::{graph_input, n_max_of, node_gather, EpisodeMap};

/// R2R's default episode length in decisions.
pub const MAX_ACTION_LEN: usize = 15;

/// How the leader's actions are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// Take the expert action (teacher forcing).
    Expert,
    /// Sample from the leader's softmax.
    Sample,
    /// Take the leader's most likely action (evaluation).
    Greedy,
}

/// Options of one rollout.
#[derive(Debug, Clone, Copy)]
pub struct RolloutOptions {
    pub policy: Policy,
    pub max_action_len: usize,
    /// Forward in training mode (dropout on).
    pub train: bool,
    /// The agents other than the leader run in evaluation mode even when `train` is set: a
    /// frozen teacher (S2, S4) gives its undisturbed knowledge, as the paper's teachers do.
    pub frozen_followers: bool,
    /// Replace every instruction by padding (the `--no-instructions` probe).
    pub no_instructions: bool,
}

/// One decision of the batch, handed to the caller to compute losses.
pub struct StepRecord<'a> {
    /// Step number, from 0.
    pub t: usize,
    /// Indices (into the rollout's episodes) of the episodes still running, in batch order.
    pub active: &'a [usize],
    /// Each agent's output for the active episodes, `logits [A, N+1]`.
    pub outputs: &'a [StepOutput],
    /// The expert action of each active episode as a logit index `[A]` u32 (0 = stop).
    pub targets: &'a Tensor,
    /// Each agent's text encoding of the active episodes (teachers read it for KD).
    pub texts: &'a [TextEncoding],
}

/// One agent's memory: every view and pooled embedding it produced this rollout, stacked
/// step by step into a *bank*, and its \[MEM\] per episode. Node embeddings are gathered from the
/// bank with one `index_select` and one `index_add` per step, instead of hundreds of tiny tensor
/// ops per episode: on CPU, candle's per-op overhead dominates at these sizes.
struct AgentMemory {
    bank: Vec<Tensor>,
    /// \[MEM\] of every episode `[B, H]`.
    mem: Tensor,
}

/// Rows of the bank per observation: 36 views and the pooled panorama.
const BANK_ROWS: usize = VIEWS + 1;

/// Angle features of the 36 views relative to the agent's heading: (sin, cos) of the relative
/// heading and of the elevation.
pub(crate) fn view_angles(heading: f64) -> [[f32; 4]; VIEWS] {
    let mut out = [[0f32; 4]; VIEWS];
    for (i, row) in out.iter_mut().enumerate() {
        let h = (i % HEADINGS) as f64 * 2.0 * PI / HEADINGS as f64 - heading;
        let e = ((i / HEADINGS) as f64 - 1.0) * PI / 6.0;
        *row = [
            h.sin() as f32,
            h.cos() as f32,
            e.sin() as f32,
            e.cos() as f32,
        ];
    }
    out
}

/// Token ids and mask `[B, L]` of a batch, padded with 0.
pub(crate) fn text_batch(
    episodes: &[&Episode],
    no_instructions: bool,
    max_len: usize,
    dev: &Device,
) -> Result<(Tensor, Tensor)> {
    let len = episodes
        .iter()
        .map(|e| e.tokens.len().min(max_len))
        .max()
        .unwrap_or(1)
        .max(1);
    let mut ids = vec![0u32; episodes.len() * len];
    let mut mask = vec![0u8; episodes.len() * len];
    if !no_instructions {
        for (b, e) in episodes.iter().enumerate() {
            for (j, &t) in e.tokens.iter().take(len).enumerate() {
                ids[b * len + j] = t;
                mask[b * len + j] = 1;
            }
        }
    }
    Ok((
        Tensor::from_vec(ids, (episodes.len(), len), dev)?,
        Tensor::from_vec(mask, (episodes.len(), len), dev)?,
    ))
}

/// The dataset's view features, or an error naming the dataset: agents cannot run without.
pub(crate) fn features_of(dataset: &Dataset) -> Result<&FeatureStore> {
    dataset.features().ok_or_else(|| {
        candle::Error::Msg(format!(
            "{}: the dataset has no features",
            dataset.root().display()
        ))
    })
}

/// Walks `episodes` with `agents` (the `leader` acts), calling `on_step` after each decision.
/// Returns each episode's trajectory in R2R submission form.
pub fn rollout(
    agents: &[&Agent],
    leader: usize,
    dataset: &Dataset,
    episodes: &[&Episode],
    opts: RolloutOptions,
    rng: &mut ChaCha8Rng,
    mut on_step: impl FnMut(&StepRecord) -> Result<()>,
) -> Result<Vec<TrajectoryRecord>> {
    let dev = Device::Cpu;
    let features = features_of(dataset)?;
    let feat_dim = features.dim();
    let bsz = episodes.len();

    // Maps and per-agent memories.
    let mut maps = Vec::with_capacity(bsz);
    for e in episodes {
        let graph = dataset
            .graph(&e.scan)
            .ok_or_else(|| candle::Error::Msg(format!("no graph for scan {}", e.scan)))?;
        let start = graph.node(e.start()).expect("validated at load");
        let goal = graph.node(e.goal()).expect("validated at load");
        maps.push(EpisodeMap::new(
            graph,
            goal,
            start,
            e.heading,
            Pose::new(e.start().to_string(), e.heading, 0.0),
        ));
    }
    let mut texts_all = Vec::with_capacity(agents.len());
    let mut memories: Vec<AgentMemory> = Vec::with_capacity(agents.len());
    let train_mode = |k: usize| opts.train && !(opts.frozen_followers && k != leader);
    // N.B. an agent that does not learn here (validation, a frozen teacher) keeps no graph
    // across steps: what its text encoding, bank and [MEM] carry is detached, so each step's
    // intermediate tensors are freed once the step is done. Attached, the whole rollout's
    // activations stayed alive until its end (GBs for a validation batch).
    let carried = |k: usize, t: Tensor| if train_mode(k) { t } else { t.detach() };
    for (k, agent) in agents.iter().enumerate() {
        let (ids, mask) = text_batch(
            episodes,
            opts.no_instructions,
            agent.config().max_text_len,
            &dev,
        )?;
        let text = agent.encode_text(&ids, &mask, train_mode(k), rng)?;
        texts_all.push(TextEncoding::new(
            carried(k, text.hidden),
            carried(k, text.attn),
            text.mask,
        ));
        memories.push(AgentMemory {
            bank: Vec::new(),
            mem: agent.initial_mem(bsz, &dev)?,
        });
    }
    let mut bank_len = 0usize;

    for t in 0..opts.max_action_len {
        let active: Vec<usize> = (0..bsz).filter(|&b| !maps[b].done).collect();
        if active.is_empty() {
            break;
        }
        let a = active.len();
        let rows = Tensor::from_vec(
            active.iter().map(|&b| b as u32).collect::<Vec<_>>(),
            a,
            &dev,
        )?;

        // Observations of the active episodes.
        let mut feats = Vec::with_capacity(a * VIEWS * feat_dim);
        let mut angles: Vec<f32> = Vec::with_capacity(a * VIEWS * 4);
        for &b in &active {
            let m = &maps[b];
            let vp = &m.graph.viewpoint(m.at).id;
            feats.extend_from_slice(
                features
                    .get(&episodes[b].scan, vp)
                    .map_err(candle::Error::wrap)?,
            );
            angles.extend(view_angles(m.heading).iter().flatten());
        }
        let pano_in = PanoInput {
            feats: Tensor::from_vec(feats, (a, VIEWS, feat_dim), &dev)?,
            angles: Tensor::from_vec(angles, (a, VIEWS, 4), &dev)?,
            mask: Tensor::ones((a, VIEWS), DType::U8, &dev)?,
        };
        // Register the current node and its neighbours in the shared maps.
        let mut views_of: Vec<Vec<(usize, usize)>> = Vec::with_capacity(a); // (view, slot)
        for (i, &b) in active.iter().enumerate() {
            let m = &mut maps[b];
            let base = bank_len + i * BANK_ROWS;
            let here = m.slot_of(m.at);
            m.visited[here] = true;
            m.last_step[here] = t as u32;
            m.visited_row[here] = Some(base + VIEWS);
            let mut seen = Vec::new();
            let neighbours: Vec<(usize, usize)> = m
                .graph
                .neighbours(m.at)
                .iter()
                .map(|nb| (nb.node, nb.view_index))
                .collect();
            for (node, view) in neighbours {
                let s = m.slot_of(node);
                if !m.visited[s] {
                    m.last_step[s] = t as u32;
                    m.seen_rows[s].push(base + view);
                }
                seen.push((view, s));
            }
            views_of.push(seen);
        }
        bank_len += a * BANK_ROWS;
        let n_max = n_max_of(&maps, &active);
        let gather = node_gather(&maps, &active, n_max, &dev)?;

        let mut outputs = Vec::with_capacity(agents.len());
        let mut texts = Vec::with_capacity(agents.len());
        for (k, agent) in agents.iter().enumerate() {
            let pano = agent.encode_panorama(&pano_in, train_mode(k), rng)?;
            let hidden = agent.config().hidden;
            let memory = &mut memories[k];
            let views = Tensor::cat(&[&pano.embeds, &pano.pooled.unsqueeze(1)?], 1)?
                .reshape((a * BANK_ROWS, hidden))?;
            memory.bank.push(carried(k, views));
            let bank = Tensor::cat(&memory.bank, 0)?;
            let node_embeds = gather.embed(&bank, a, n_max, hidden)?;
            let mem_active = if a == bsz {
                memory.mem.clone()
            } else {
                memory.mem.index_select(&rows, 0)?
            };
            let graph_in = graph_input(
                &maps,
                &active,
                &views_of,
                n_max,
                t,
                agent.config().max_steps,
                &dev,
            )?
            .with(node_embeds, mem_active.clone());
            let text = if a == bsz {
                texts_all[k].clone()
            } else {
                texts_all[k].select_rows(&rows)?
            };
            let out = agent.step(&text, &pano, &graph_in, train_mode(k), rng)?;
            let memory = &mut memories[k];
            let new_mem = if a == bsz {
                out.new_mem.clone()
            } else {
                // Replace the active rows: mem + scatter(new − old).
                memory
                    .mem
                    .index_add(&rows, &(&out.new_mem - &mem_active)?, 0)?
            };
            memory.mem = carried(k, new_mem);
            outputs.push(out);
            texts.push(text);
        }

        // Expert targets and the leader's actions.
        let experts: Vec<u32> = active
            .iter()
            .map(|&b| maps[b].expert().map_or(0, |s| s as u32 + 1))
            .collect();
        let targets = Tensor::from_vec(experts.clone(), a, &dev)?;
        on_step(&StepRecord {
            t,
            active: &active,
            outputs: &outputs,
            targets: &targets,
            texts: &texts,
        })?;
        let logits: Vec<Vec<f32>> = outputs[leader].logits.to_vec2()?;
        // The expert's own walk ends where it stops, at the goal.
        let return_to_best_stop = opts.policy != Policy::Expert;
        for (i, &b) in active.iter().enumerate() {
            let m = &mut maps[b];
            let here = m.slot[&m.at];
            m.stop_prob[here] = softmax_at(&logits[i], 0);
            let action = match opts.policy {
                Policy::Expert => experts[i] as usize,
                Policy::Greedy => argmax(&logits[i]),
                Policy::Sample => sample(&logits[i], rng),
            };
            if action == 0 {
                m.finish(return_to_best_stop);
                continue;
            }
            let target = m.nodes[action - 1];
            m.travel_to(target);
            if t + 1 == opts.max_action_len || m.selectable().next().is_none() {
                // Out of decisions, or nothing left to explore.
                m.finish(return_to_best_stop);
            }
        }
    }
    Ok(episodes
        .iter()
        .zip(maps)
        .map(|(e, m)| TrajectoryRecord {
            instr_id: e.instr_id.clone(),
            trajectory: m.trajectory,
        })
        .collect())
}

/// softmax(logits)[k], computed stably.
fn softmax_at(logits: &[f32], k: usize) -> f32 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let total: f32 = logits.iter().map(|&l| (l - max).exp()).sum();
    (logits[k] - max).exp() / total
}

fn argmax(logits: &[f32]) -> usize {
    logits
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))
        .map_or(0, |(i, _)| i)
}

/// Samples from softmax(logits) with our seeded RNG; masked logits have probability 0.
fn sample(logits: &[f32], rng: &mut ChaCha8Rng) -> usize {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f64> = logits.iter().map(|&l| ((l - max) as f64).exp()).collect();
    let total: f64 = weights.iter().sum();
    let mut u = rng.gen::<f64>() * total;
    for (i, w) in weights.iter().enumerate() {
        if u < *w {
            return i;
        }
        u -= w;
    }
    argmax(logits)
}

#[cfg(test)]
mod tests;
