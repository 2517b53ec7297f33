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
//! observe the same panoramas and the same map, but keep their own node embeddings and [MEM].
//! This is how a frozen teacher runs "on the student's own trajectory" in S2/S4 (Sec. 4.4).
//!
//! Episodes end on stop, after `max_action_len` decisions, or when no unvisited node is left.
//! An agent acting by itself (sampling, greedy) then walks back to the visited node where its
//! stop probability was highest, as DUET does; the expert's walk ends where it stops.

use std::collections::HashMap;
use std::f64::consts::PI;

use candle::{DType, Device, Result, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::env::features::FeatureStore;
use crate::env::graph::{direction, NavGraph, HEADINGS, VIEWS};
use crate::env::{Dataset, Episode};
use crate::eval::{Pose, TrajectoryRecord};
use crate::model::{Agent, GraphInput, PanoInput, StepOutput, TextEncoding};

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

/// Per-episode map: node order is first-seen, shared by every agent.
struct EpisodeMap<'g> {
    graph: &'g NavGraph,
    goal: usize,
    at: usize,
    heading: f64,
    nodes: Vec<usize>,
    slot: HashMap<usize, usize>,
    visited: Vec<bool>,
    last_step: Vec<u32>,
    /// Per node slot: the bank row of its pooled panorama (latest visit), and the bank rows of
    /// the views that saw it while unvisited. Bank rows are the same for every agent.
    visited_row: Vec<Option<usize>>,
    seen_rows: Vec<Vec<usize>>,
    /// Per node slot: the leader's stop probability when it stood there (−∞ if never).
    stop_prob: Vec<f32>,
    trajectory: Vec<Pose>,
    done: bool,
}

/// One agent's memory: every view and pooled embedding it produced this rollout, stacked
/// step by step into a *bank*, and its [MEM] per episode. Node embeddings are gathered from the
/// bank with one `index_select` and one `index_add` per step, instead of hundreds of tiny tensor
/// ops per episode: on CPU, candle's per-op overhead dominates at these sizes.
struct AgentMemory {
    bank: Vec<Tensor>,
    /// [MEM] of every episode `[B, H]`.
    mem: Tensor,
}

/// Rows of the bank per observation: 36 views and the pooled panorama.
const BANK_ROWS: usize = VIEWS + 1;

impl<'g> EpisodeMap<'g> {
    /// An episode at node `at` facing `heading`, nothing seen yet; `start` is its first pose.
    fn new(graph: &'g NavGraph, goal: usize, at: usize, heading: f64, start: Pose) -> Self {
        Self {
            graph,
            goal,
            at,
            heading,
            nodes: vec![],
            slot: HashMap::new(),
            visited: vec![],
            last_step: vec![],
            visited_row: vec![],
            seen_rows: vec![],
            stop_prob: vec![],
            trajectory: vec![start],
            done: false,
        }
    }

    fn slot_of(&mut self, node: usize) -> usize {
        if let Some(&s) = self.slot.get(&node) {
            return s;
        }
        let s = self.nodes.len();
        self.nodes.push(node);
        self.slot.insert(node, s);
        self.visited.push(false);
        self.last_step.push(0);
        self.visited_row.push(None);
        self.seen_rows.push(Vec::new());
        self.stop_prob.push(f32::NEG_INFINITY);
        s
    }

    /// Ends the episode. Like DUET, an agent that acts by itself finishes at the visited node
    /// where its stop probability was highest, walking back there through visited nodes: it
    /// may have passed the goal before deciding to stop, and the map remembers where.
    fn finish(&mut self, return_to_best_stop: bool) {
        self.done = true;
        if !return_to_best_stop {
            return;
        }
        let best = (0..self.nodes.len())
            .filter(|&s| self.visited[s])
            .max_by(|&a, &b| {
                self.stop_prob[a]
                    .total_cmp(&self.stop_prob[b])
                    .then(b.cmp(&a))
            });
        if let Some(s) = best {
            let node = self.nodes[s];
            if node != self.at && self.stop_prob[s].is_finite() {
                self.travel_to(node);
            }
        }
    }

    fn selectable(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.nodes.len()).filter(|&s| !self.visited[s])
    }

    /// The expert action as a slot (`None` = stop): the next hop towards the goal when it is
    /// selectable, otherwise the frontier node minimising d(here, n) + d(n, goal).
    fn expert(&self) -> Option<usize> {
        if self.at == self.goal {
            return None;
        }
        if let Some(hop) = self.graph.next_hop(self.at, self.goal) {
            if let Some(&s) = self.slot.get(&hop) {
                if !self.visited[s] {
                    return Some(s);
                }
            }
        }
        self.selectable().min_by(|&a, &b| {
            let cost = |s: usize| {
                let n = self.nodes[s];
                self.graph.distance(self.at, n) + self.graph.distance(n, self.goal)
            };
            cost(a).total_cmp(&cost(b)).then(a.cmp(&b))
        })
    }

    /// Moves to `target` through visited nodes (Dijkstra on the visited subgraph), appending
    /// every viewpoint passed to the trajectory.
    fn travel_to(&mut self, target: usize) {
        let route = self.route_through_visited(target);
        for next in route {
            let (a, b) = (self.graph.viewpoint(self.at), self.graph.viewpoint(next));
            let (heading, elevation) = direction(a.position, b.position);
            self.heading = heading;
            self.at = next;
            self.trajectory.push(Pose::new(
                self.graph.viewpoint(next).id.clone(),
                heading,
                elevation,
            ));
        }
    }

    fn route_through_visited(&self, target: usize) -> Vec<usize> {
        if self.graph.are_adjacent(self.at, target) {
            return vec![target];
        }
        // Dijkstra over visited nodes; the last hop may leave them to reach the frontier target.
        let n = self.nodes.len();
        let mut dist = vec![f64::INFINITY; n];
        let mut prev = vec![usize::MAX; n];
        let mut done = vec![false; n];
        let start = self.slot[&self.at];
        let goal = self.slot[&target];
        dist[start] = 0.0;
        while let Some(u) = (0..n)
            .filter(|&s| !done[s] && dist[s].is_finite())
            .min_by(|&a, &b| dist[a].total_cmp(&dist[b]))
        {
            done[u] = true;
            if u == goal {
                break;
            }
            if u != start && !self.visited[u] {
                continue; // frontier nodes are not passed through
            }
            for nb in self.graph.neighbours(self.nodes[u]) {
                if let Some(&v) = self.slot.get(&nb.node) {
                    let d = dist[u] + nb.length;
                    if d < dist[v] {
                        dist[v] = d;
                        prev[v] = u;
                    }
                }
            }
        }
        let mut route = Vec::new();
        let mut s = goal;
        while s != start && s != usize::MAX {
            route.push(self.nodes[s]);
            s = prev[s];
        }
        route.reverse();
        route
    }
}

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

fn n_max_of(maps: &[EpisodeMap], active: &[usize]) -> usize {
    active
        .iter()
        .map(|&b| maps[b].nodes.len())
        .max()
        .unwrap_or(1)
        .max(1)
}

/// Which bank rows make each node's embedding, with their weights: a visited node is its
/// pooled panorama (weight 1), an unvisited one the mean of the views that saw it.
struct NodeGather {
    rows: Tensor,
    weights: Tensor,
    targets: Tensor,
}

fn node_gather(
    maps: &[EpisodeMap],
    active: &[usize],
    n_max: usize,
    dev: &Device,
) -> Result<NodeGather> {
    let (mut rows, mut weights, mut targets) = (Vec::new(), Vec::new(), Vec::new());
    for (i, &b) in active.iter().enumerate() {
        let m = &maps[b];
        for s in 0..m.nodes.len() {
            let target = (i * n_max + s) as u32;
            if let Some(r) = m.visited_row[s] {
                rows.push(r as u32);
                weights.push(1f32);
                targets.push(target);
            } else {
                let w = 1.0 / m.seen_rows[s].len().max(1) as f32;
                for &r in &m.seen_rows[s] {
                    rows.push(r as u32);
                    weights.push(w);
                    targets.push(target);
                }
            }
        }
    }
    let n = rows.len();
    Ok(NodeGather {
        rows: Tensor::from_vec(rows, n, dev)?,
        weights: Tensor::from_vec(weights, (n, 1), dev)?,
        targets: Tensor::from_vec(targets, n, dev)?,
    })
}

impl NodeGather {
    /// Node embeddings `[A, N, H]` from the agent's bank `[rows, H]`.
    fn embed(&self, bank: &Tensor, a: usize, n_max: usize, hidden: usize) -> Result<Tensor> {
        let picked = bank
            .index_select(&self.rows, 0)?
            .broadcast_mul(&self.weights)?;
        Tensor::zeros((a * n_max, hidden), DType::F32, bank.device())?
            .index_add(&self.targets, &picked, 0)?
            .reshape((a, n_max, hidden))
    }
}

/// The map part of the step input; node embeddings and [MEM] are added per agent.
struct MapInput {
    view_to_node: Tensor,
    node_mask: Tensor,
    node_visited: Tensor,
    node_steps: Tensor,
    node_dist: Tensor,
}

impl MapInput {
    fn with(self, node_embeds: Tensor, mem: Tensor) -> GraphInput {
        GraphInput {
            view_to_node: self.view_to_node,
            node_embeds,
            node_mask: self.node_mask,
            node_visited: self.node_visited,
            node_steps: self.node_steps,
            node_dist: self.node_dist,
            mem,
        }
    }
}

fn graph_input(
    maps: &[EpisodeMap],
    active: &[usize],
    views_of: &[Vec<(usize, usize)>],
    n_max: usize,
    t: usize,
    max_steps: usize,
    dev: &Device,
) -> Result<MapInput> {
    let a = active.len();
    let mut view_to_node = vec![-1i64; a * VIEWS];
    let mut node_mask = vec![0u8; a * n_max];
    let mut node_visited = vec![0u8; a * n_max];
    let mut node_steps = vec![0u32; a * n_max];
    let mut node_dist = vec![0f32; a * n_max];
    let cap = max_steps.saturating_sub(1) as u32;
    for (i, &b) in active.iter().enumerate() {
        let m = &maps[b];
        for &(view, s) in &views_of[i] {
            // When two neighbours share a view, the nearer one keeps it; the other stays
            // reachable through the global map.
            let cell = &mut view_to_node[i * VIEWS + view];
            let better = *cell < 0 || {
                let cur = m.nodes[*cell as usize];
                m.graph.distance(m.at, m.nodes[s]) < m.graph.distance(m.at, cur)
            };
            if better {
                *cell = s as i64;
            }
        }
        for s in 0..m.nodes.len() {
            let j = i * n_max + s;
            node_mask[j] = 1;
            node_visited[j] = m.visited[s] as u8;
            node_steps[j] = m.last_step[s].min(cap).min(t as u32);
            node_dist[j] = m.graph.distance(m.at, m.nodes[s]) as f32;
        }
    }
    Ok(MapInput {
        view_to_node: Tensor::from_vec(view_to_node, (a, VIEWS), dev)?,
        node_mask: Tensor::from_vec(node_mask, (a, n_max), dev)?,
        node_visited: Tensor::from_vec(node_visited, (a, n_max), dev)?,
        node_steps: Tensor::from_vec(node_steps, (a, n_max), dev)?,
        node_dist: Tensor::from_vec(node_dist, (a, n_max), dev)?,
    })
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
mod tests {
    use super::*;
    use crate::env::graph::ConnectivityEntry;

    /// A corridor a — b — c — d, 2 m apart along +y.
    fn corridor() -> NavGraph {
        let n = 4;
        let entries: Vec<ConnectivityEntry> = (0..n)
            .map(|i| {
                ConnectivityEntry::at(
                    ["a", "b", "c", "d"][i],
                    [0.0, 2.0 * i as f64, 0.0],
                    true,
                    (0..n).map(|j| j + 1 == i || i + 1 == j).collect(),
                )
            })
            .collect();
        NavGraph::from_entries("corridor", &entries).unwrap()
    }

    fn walked_to_d(g: &NavGraph) -> EpisodeMap<'_> {
        let mut m = EpisodeMap::new(g, 1, 0, 0.0, Pose::new("a", 0.0, 0.0));
        // Visit a, b, c with stop probabilities 0.1, 0.7, 0.2, then move on to d.
        for (node, p) in [(0, 0.1), (1, 0.7), (2, 0.2)] {
            let s = m.slot_of(node);
            m.visited[s] = true;
            m.stop_prob[s] = p;
            for nb in g.neighbours(node).to_vec() {
                m.slot_of(nb.node);
            }
            let next = node + 1;
            m.travel_to(next);
        }
        m
    }

    #[test]
    fn finishing_walks_back_to_the_most_likely_stop_through_adjacent_steps() {
        let g = corridor();
        let mut m = walked_to_d(&g);
        assert_eq!(m.at, 3);
        m.finish(true);
        assert!(m.done);
        let ids: Vec<&str> = m.trajectory.iter().map(|p| p.viewpoint.as_str()).collect();
        assert_eq!(
            ids,
            ["a", "b", "c", "d", "c", "b"],
            "back to b, one edge at a time"
        );
    }

    #[test]
    fn the_expert_finishes_where_it_stands() {
        let g = corridor();
        let mut m = walked_to_d(&g);
        m.finish(false);
        assert_eq!(m.trajectory.last().unwrap().viewpoint, "d");
    }

    #[test]
    fn softmax_at_matches_the_definition() {
        let p = softmax_at(&[0.0, (2f32).ln(), MASKED], 1);
        assert!((p - 2.0 / 3.0).abs() < 1e-6, "{p}");
    }

    const MASKED: f32 = crate::model::MASKED_LOGIT;
}
