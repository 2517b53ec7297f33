//! Navigation graphs: the viewpoints of one scan, the edges an agent may move along, and the
//! all-pairs shortest paths that evaluation and the expert policy need.
//!
//! Invariants: edges are undirected (the connectivity format lists them from both ends; we add
//! each once per direction), edge lengths are Euclidean distances between viewpoint positions,
//! and `distance(a, b)` is the weighted shortest-path length — exactly the quantity R2R's
//! evaluation takes from `networkx.all_pairs_dijkstra_path_length`.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};
use std::f64::consts::PI;
use std::path::Path;

use serde::Deserialize;

use super::error::{EnvError, Result};

/// Views in a panorama: 12 headings × 3 elevations, as Matterport features are extracted.
pub const VIEWS: usize = 36;
/// Headings per elevation row (30° apart).
pub const HEADINGS: usize = 12;

/// One navigable location.
#[derive(Debug, Clone, PartialEq)]
pub struct Viewpoint {
    pub id: String,
    /// Camera position (x, y, z) in metres: `pose[3]`, `pose[7]`, `pose[11]`.
    pub position: [f64; 3],
}

/// An edge as seen from its start.
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbour {
    /// Index of the neighbouring viewpoint in the graph.
    pub node: usize,
    /// Euclidean distance in metres.
    pub length: f64,
    /// Absolute heading towards the neighbour, radians in [0, 2π), clockwise from +y
    /// (Matterport's convention: `atan2(dx, dy)`).
    pub heading: f64,
    /// Elevation towards the neighbour, radians, positive up.
    pub elevation: f64,
    /// The panorama view (0–35) that faces the neighbour: see [`view_index`].
    pub view_index: usize,
}

/// The panorama view facing a direction: row 0 (views 0–11) looks down (−30°), row 1 (12–23)
/// is level, row 2 (24–35) looks up (+30°); within a row, view k faces heading k·30°.
/// Elevations within ±15° of level fall on the level row, as the 30°-spaced rows split them.
pub fn view_index(heading: f64, elevation: f64) -> usize {
    let step = 2.0 * PI / HEADINGS as f64;
    let col = ((heading.rem_euclid(2.0 * PI) / step).round() as usize) % HEADINGS;
    let row = if elevation < -PI / 12.0 {
        0
    } else if elevation > PI / 12.0 {
        2
    } else {
        1
    };
    row * HEADINGS + col
}

/// Heading (clockwise from +y) and elevation of the direction from `a` to `b`.
pub fn direction(a: [f64; 3], b: [f64; 3]) -> (f64, f64) {
    let (dx, dy, dz) = (b[0] - a[0], b[1] - a[1], b[2] - a[2]);
    let heading = dx.atan2(dy).rem_euclid(2.0 * PI);
    let elevation = dz.atan2(dx.hypot(dy));
    (heading, elevation)
}

/// The navigation graph of one scan with all-pairs shortest paths precomputed.
#[derive(Debug, Clone)]
pub struct NavGraph {
    scan: String,
    nodes: Vec<Viewpoint>,
    index: HashMap<String, usize>,
    adjacency: Vec<Vec<Neighbour>>,
    /// `dist[s * n + t]`: shortest-path length from s to t (∞ if unreachable).
    dist: Vec<f64>,
    /// `next[s * n + t]`: first node after s on a shortest path to t (`NO_HOP` if none or s = t).
    next: Vec<u32>,
}

const NO_HOP: u32 = u32::MAX;

/// One entry of a `{scan}_connectivity.json` file, as the Matterport3D simulator ships them.
#[derive(Debug, Clone, Deserialize)]
pub struct ConnectivityEntry {
    pub image_id: String,
    pub pose: Vec<f64>,
    pub included: bool,
    pub unobstructed: Vec<bool>,
    #[serde(default)]
    pub visible: Vec<bool>,
    #[serde(default)]
    pub height: Option<f64>,
}

impl ConnectivityEntry {
    /// An entry at `position` with an identity rotation, as small hand-built graphs need.
    pub fn at(
        id: impl Into<String>,
        position: [f64; 3],
        included: bool,
        unobstructed: Vec<bool>,
    ) -> Self {
        let [x, y, z] = position;
        let pose = vec![
            1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0,
        ];
        ConnectivityEntry {
            image_id: id.into(),
            pose,
            included,
            unobstructed,
            visible: vec![],
            height: None,
        }
    }
}

impl NavGraph {
    /// Reads `{scan}_connectivity.json`.
    pub fn load(path: &Path, scan: &str) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| EnvError::io(path, e))?;
        let entries: Vec<ConnectivityEntry> =
            serde_json::from_str(&text).map_err(|e| EnvError::json(path, e))?;
        Self::from_entries(scan, &entries).map_err(|message| EnvError::invalid(path, message))
    }

    /// Builds the graph: a node per included viewpoint, an edge i–j when both are included and
    /// `unobstructed[j]` holds on i (or `unobstructed[i]` on j: edges are undirected).
    pub fn from_entries(
        scan: &str,
        entries: &[ConnectivityEntry],
    ) -> std::result::Result<Self, String> {
        let n_all = entries.len();
        let mut nodes = Vec::new();
        let mut local = vec![usize::MAX; n_all];
        for (i, e) in entries.iter().enumerate() {
            if e.pose.len() != 16 {
                return Err(format!(
                    "entry {i} ({}): pose has {} values, expected 16",
                    e.image_id,
                    e.pose.len()
                ));
            }
            if e.unobstructed.len() != n_all {
                return Err(format!(
                    "entry {i} ({}): unobstructed has {} values, expected {n_all}",
                    e.image_id,
                    e.unobstructed.len()
                ));
            }
            if e.included {
                local[i] = nodes.len();
                nodes.push(Viewpoint {
                    id: e.image_id.clone(),
                    position: [e.pose[3], e.pose[7], e.pose[11]],
                });
            }
        }
        let mut index = HashMap::with_capacity(nodes.len());
        for (k, v) in nodes.iter().enumerate() {
            if index.insert(v.id.clone(), k).is_some() {
                return Err(format!("viewpoint {} appears twice", v.id));
            }
        }
        let n = nodes.len();
        let mut linked = vec![false; n * n];
        for (i, e) in entries.iter().enumerate() {
            for (j, &open) in e.unobstructed.iter().enumerate() {
                if open && i != j && local[i] != usize::MAX && local[j] != usize::MAX {
                    let (a, b) = (local[i], local[j]);
                    linked[a * n + b] = true;
                    linked[b * n + a] = true;
                }
            }
        }
        let mut adjacency = vec![Vec::new(); n];
        for a in 0..n {
            for b in 0..n {
                if linked[a * n + b] {
                    let (pa, pb) = (nodes[a].position, nodes[b].position);
                    let length = euclidean(pa, pb);
                    let (heading, elevation) = direction(pa, pb);
                    adjacency[a].push(Neighbour {
                        node: b,
                        length,
                        heading,
                        elevation,
                        view_index: view_index(heading, elevation),
                    });
                }
            }
        }
        let (dist, next) = all_pairs_shortest_paths(&adjacency);
        Ok(NavGraph {
            scan: scan.to_string(),
            nodes,
            index,
            adjacency,
            dist,
            next,
        })
    }

    pub fn scan(&self) -> &str {
        &self.scan
    }

    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    pub fn viewpoints(&self) -> &[Viewpoint] {
        &self.nodes
    }

    pub fn viewpoint(&self, node: usize) -> &Viewpoint {
        &self.nodes[node]
    }

    /// The node index of a viewpoint id.
    pub fn node(&self, viewpoint: &str) -> Option<usize> {
        self.index.get(viewpoint).copied()
    }

    pub fn neighbours(&self, node: usize) -> &[Neighbour] {
        &self.adjacency[node]
    }

    pub fn are_adjacent(&self, a: usize, b: usize) -> bool {
        self.adjacency[a].iter().any(|nb| nb.node == b)
    }

    /// Number of undirected edges.
    pub fn edge_count(&self) -> usize {
        self.adjacency.iter().map(Vec::len).sum::<usize>() / 2
    }

    /// Shortest-path length in metres (∞ when unreachable).
    pub fn distance(&self, a: usize, b: usize) -> f64 {
        self.dist[a * self.len() + b]
    }

    /// The first node after `from` on a shortest path to `to`; `None` when `from == to` or `to`
    /// is unreachable. This is the expert action of imitation learning.
    pub fn next_hop(&self, from: usize, to: usize) -> Option<usize> {
        match self.next[from * self.len() + to] {
            NO_HOP => None,
            hop => Some(hop as usize),
        }
    }

    /// The whole shortest path from `a` to `b`, both ends included.
    pub fn shortest_path(&self, a: usize, b: usize) -> Option<Vec<usize>> {
        if !self.distance(a, b).is_finite() {
            return None;
        }
        let mut path = vec![a];
        let mut at = a;
        while at != b {
            at = self.next_hop(at, b)?;
            path.push(at);
        }
        Some(path)
    }
}

pub(crate) fn euclidean(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[derive(PartialEq)]
struct Frontier {
    dist: f64,
    node: usize,
    first_hop: u32,
}

impl Eq for Frontier {}

impl Ord for Frontier {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on distance; ties broken by node index so results do not depend on heap order.
        other
            .dist
            .total_cmp(&self.dist)
            .then_with(|| other.node.cmp(&self.node))
    }
}

impl PartialOrd for Frontier {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// Dijkstra from every node, remembering the first hop of each shortest path. Matterport
/// graphs have at most a few hundred nodes, so n Dijkstras are cheap and exact.
fn all_pairs_shortest_paths(adjacency: &[Vec<Neighbour>]) -> (Vec<f64>, Vec<u32>) {
    let n = adjacency.len();
    let mut dist = vec![f64::INFINITY; n * n];
    let mut next = vec![NO_HOP; n * n];
    let mut heap = BinaryHeap::new();
    for s in 0..n {
        let row = s * n;
        dist[row + s] = 0.0;
        let mut done = vec![false; n];
        heap.clear();
        heap.push(Frontier {
            dist: 0.0,
            node: s,
            first_hop: NO_HOP,
        });
        while let Some(Frontier {
            dist: d,
            node,
            first_hop,
        }) = heap.pop()
        {
            if done[node] {
                continue;
            }
            done[node] = true;
            next[row + node] = first_hop;
            for nb in &adjacency[node] {
                let nd = d + nb.length;
                if nd < dist[row + nb.node] {
                    dist[row + nb.node] = nd;
                    let hop = if node == s { nb.node as u32 } else { first_hop };
                    heap.push(Frontier {
                        dist: nd,
                        node: nb.node,
                        first_hop: hop,
                    });
                }
            }
        }
    }
    (dist, next)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(id: &str, pos: [f64; 3], included: bool, open: &[bool]) -> ConnectivityEntry {
        ConnectivityEntry::at(id, pos, included, open.to_vec())
    }

    /// a(0,0) — b(3,0) — c(3,4), plus a–c directly (5 m), and an excluded d linked to a.
    fn triangle() -> NavGraph {
        let entries = vec![
            entry("a", [0.0, 0.0, 0.0], true, &[false, true, true, true]),
            entry("b", [3.0, 0.0, 0.0], true, &[true, false, true, false]),
            entry("c", [3.0, 4.0, 0.0], true, &[true, true, false, false]),
            entry("d", [0.0, 1.0, 0.0], false, &[true, false, false, false]),
        ];
        NavGraph::from_entries("t", &entries).unwrap()
    }

    #[test]
    fn excluded_viewpoints_are_not_nodes() {
        let g = triangle();
        assert_eq!(g.len(), 3);
        assert_eq!(g.node("d"), None);
        assert_eq!(g.edge_count(), 3);
    }

    #[test]
    fn distances_and_next_hops_match_hand_computation() {
        let g = triangle();
        let (a, b, c) = (
            g.node("a").unwrap(),
            g.node("b").unwrap(),
            g.node("c").unwrap(),
        );
        assert_eq!(g.distance(a, b), 3.0);
        assert_eq!(g.distance(b, c), 4.0);
        assert_eq!(g.distance(a, c), 5.0); // direct edge beats 3 + 4
        assert_eq!(g.next_hop(a, c), Some(c));
        assert_eq!(g.next_hop(a, a), None);
        assert_eq!(g.shortest_path(b, a), Some(vec![b, a]));
    }

    #[test]
    fn shortest_path_takes_detours_when_shorter() {
        // a—b—c in a line with a long a–c edge: a→c goes through b.
        let entries = vec![
            entry("a", [0.0, 0.0, 0.0], true, &[false, true, true]),
            entry("b", [1.0, 0.0, 0.0], true, &[true, false, true]),
            entry("c", [2.0, 0.0, 0.0], true, &[true, true, false]),
        ];
        let mut g = NavGraph::from_entries("line", &entries).unwrap();
        // Make the direct edge artificially long to force the detour.
        for (from, row) in g.adjacency.iter_mut().enumerate() {
            for nb in row.iter_mut() {
                if from + nb.node == 2 && from != 1 {
                    nb.length = 10.0;
                }
            }
        }
        let (dist, next) = all_pairs_shortest_paths(&g.adjacency);
        assert_eq!(dist[2], 2.0);
        assert_eq!(next[2], 1);
    }

    #[test]
    fn headings_follow_matterport_convention() {
        // +y is heading 0, +x is 90° (turning right is positive).
        let (h, e) = direction([0.0; 3], [0.0, 1.0, 0.0]);
        assert!(h.abs() < 1e-12 && e.abs() < 1e-12);
        let (h, _) = direction([0.0; 3], [1.0, 0.0, 0.0]);
        assert!((h - PI / 2.0).abs() < 1e-12);
        let (h, _) = direction([0.0; 3], [-1.0, 0.0, 0.0]);
        assert!((h - 3.0 * PI / 2.0).abs() < 1e-12);
        assert_eq!(view_index(0.0, 0.0), 12);
        assert_eq!(view_index(PI / 2.0, 0.0), 15);
        assert_eq!(view_index(2.0 * PI - 0.1, 0.0), 12); // wraps to heading 0
        assert_eq!(view_index(PI, -0.5), 6);
        assert_eq!(view_index(PI, 0.5), 30);
    }

    #[test]
    fn malformed_entries_are_named() {
        let mut bad = entry("a", [0.0; 3], true, &[false]);
        bad.pose.pop();
        let err = NavGraph::from_entries("s", &[bad]).unwrap_err();
        assert!(
            err.contains("entry 0 (a)") && err.contains("pose has 15"),
            "{err}"
        );
        let bad = entry("a", [0.0; 3], true, &[false, false]);
        let err = NavGraph::from_entries("s", &[bad]).unwrap_err();
        assert!(
            err.contains("unobstructed has 2 values, expected 1"),
            "{err}"
        );
    }
}
