//! The map a rollout keeps per episode (node order first-seen, visited and frontier nodes, the
//! bank rows each node's embedding is made of), and the map part of each step's input.

use std::collections::HashMap;

use candle::{DType, Device, Result, Tensor};

use crate::env::graph::{direction, NavGraph, VIEWS};
use crate::eval::Pose;
use crate::model::GraphInput;

/// Per-episode map: node order is first-seen, shared by every agent.
pub(super) struct EpisodeMap<'g> {
    pub(super) graph: &'g NavGraph,
    pub(super) goal: usize,
    pub(super) at: usize,
    pub(super) heading: f64,
    pub(super) nodes: Vec<usize>,
    pub(super) slot: HashMap<usize, usize>,
    pub(super) visited: Vec<bool>,
    pub(super) last_step: Vec<u32>,
    /// Per node slot: the bank row of its pooled panorama (latest visit), and the bank rows of
    /// the views that saw it while unvisited. Bank rows are the same for every agent.
    pub(super) visited_row: Vec<Option<usize>>,
    pub(super) seen_rows: Vec<Vec<usize>>,
    /// Per node slot: the leader's stop probability when it stood there (−∞ if never).
    pub(super) stop_prob: Vec<f32>,
    pub(super) trajectory: Vec<Pose>,
    pub(super) done: bool,
}

impl<'g> EpisodeMap<'g> {
    /// An episode at node `at` facing `heading`, nothing seen yet; `start` is its first pose.
    pub(super) fn new(
        graph: &'g NavGraph,
        goal: usize,
        at: usize,
        heading: f64,
        start: Pose,
    ) -> Self {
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

    pub(super) fn slot_of(&mut self, node: usize) -> usize {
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
    pub(super) fn finish(&mut self, return_to_best_stop: bool) {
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

    pub(super) fn selectable(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.nodes.len()).filter(|&s| !self.visited[s])
    }

    /// The expert action as a slot (`None` = stop): the next hop towards the goal when it is
    /// selectable, otherwise the frontier node minimising d(here, n) + d(n, goal).
    pub(super) fn expert(&self) -> Option<usize> {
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
    pub(super) fn travel_to(&mut self, target: usize) {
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

    pub(super) fn route_through_visited(&self, target: usize) -> Vec<usize> {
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

pub(super) fn n_max_of(maps: &[EpisodeMap], active: &[usize]) -> usize {
    active
        .iter()
        .map(|&b| maps[b].nodes.len())
        .max()
        .unwrap_or(1)
        .max(1)
}

/// Which bank rows make each node's embedding, with their weights: a visited node is its
/// pooled panorama (weight 1), an unvisited one the mean of the views that saw it.
pub(super) struct NodeGather {
    rows: Tensor,
    weights: Tensor,
    targets: Tensor,
}

pub(super) fn node_gather(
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
    pub(super) fn embed(
        &self,
        bank: &Tensor,
        a: usize,
        n_max: usize,
        hidden: usize,
    ) -> Result<Tensor> {
        let picked = bank
            .index_select(&self.rows, 0)?
            .broadcast_mul(&self.weights)?;
        Tensor::zeros((a * n_max, hidden), DType::F32, bank.device())?
            .index_add(&self.targets, &picked, 0)?
            .reshape((a, n_max, hidden))
    }
}

/// The map part of the step input; node embeddings and [MEM] are added per agent.
pub(super) struct MapInput {
    view_to_node: Tensor,
    node_mask: Tensor,
    node_visited: Tensor,
    node_steps: Tensor,
    node_dist: Tensor,
}

impl MapInput {
    pub(super) fn with(self, node_embeds: Tensor, mem: Tensor) -> GraphInput {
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

pub(super) fn graph_input(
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
