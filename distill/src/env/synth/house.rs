//! One synthetic house: a floor plan of typed rooms, a viewpoint graph laid over it, and the
//! R2R-like paths it offers.
//!
//! The plan is a jittered lattice of viewpoints 2.25 m apart, cut into rectangular rooms by a
//! random binary space partition; rooms are joined by doors along a random spanning tree (so
//! the graph is connected) plus a few extra doors (so there are loops, as in real houses).
//! Inside a room, lattice neighbours are joined, and diagonal neighbours too when they are
//! within 3 m and would not share a view direction with another neighbour. The lattice spacing
//! and jitter keep every edge in 1.5–3 m by construction; the whole plan is then rotated by a
//! random angle so edges point in every direction, not only along the axes.

use std::collections::{BTreeMap, BTreeSet};

use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};

use super::catalogue::{object_index, RoomKind, GENERIC_OBJECTS};
use super::{heading_between, view_sector};

/// Lattice spacing in metres: the typical edge length.
const SPACING: f64 = 2.25;
/// Uniform jitter of each lattice coordinate, in metres. With [`SPACING`] it bounds lattice
/// edges to about 1.65–2.91 m.
const JITTER: f64 = 0.3;
/// Edge lengths the issue asks for (metres).
pub(crate) const MIN_EDGE: f64 = 1.5;
pub(crate) const MAX_EDGE: f64 = 3.0;
/// Viewpoints per house.
pub(crate) const MIN_VIEWPOINTS: usize = 20;
pub(crate) const MAX_VIEWPOINTS: usize = 40;
/// R2R-like paths: 4–7 viewpoints and 7–15 m.
pub(crate) const MIN_PATH_NODES: usize = 4;
pub(crate) const MAX_PATH_NODES: usize = 7;
pub(crate) const MIN_PATH_M: f64 = 7.0;
pub(crate) const MAX_PATH_M: f64 = 15.0;
/// A viewpoint sees another when they share a room or a door joins their rooms, up to this
/// distance (metres); the `visible` flags and the far part of the features follow it.
pub(crate) const VISIBLE_RANGE: f64 = 8.0;
/// A house is rejected and redrawn when it offers fewer distinct R2R-like paths than this,
/// so every house can serve the default number of train and validation paths.
const MIN_CANDIDATE_PATHS: usize = 60;
/// Headings closer than this (radians) to the border of two 30° view sectors are avoided,
/// so that any rounding convention picks the same view for a neighbour.
const SECTOR_MARGIN: f64 = 1e-3;

#[derive(Clone, Copy, Debug)]
struct Rect {
    x: usize,
    y: usize,
    w: usize,
    h: usize,
}

impl Rect {
    fn area(&self) -> usize {
        self.w * self.h
    }
    fn contains(&self, x: usize, y: usize) -> bool {
        x >= self.x && x < self.x + self.w && y >= self.y && y < self.y + self.h
    }
}

#[derive(Clone, Debug)]
pub(crate) struct Room {
    pub kind: RoomKind,
}

#[derive(Clone, Debug)]
pub(crate) struct Viewpoint {
    /// 32 hex characters, like Matterport's image ids.
    pub id: String,
    pub room: usize,
    /// Camera position in metres; z is the camera height above the floor at z = 0.
    pub pos: [f64; 3],
    /// The landmark object next to this viewpoint: an index into the catalogue's object names.
    pub object: usize,
}

#[derive(Clone, Debug)]
pub(crate) struct House {
    pub scan: String,
    pub rooms: Vec<Room>,
    pub viewpoints: Vec<Viewpoint>,
    /// Sorted neighbour lists; symmetric.
    pub adj: Vec<Vec<usize>>,
    /// `visible[i][j]`: j is in line of sight of i (symmetric, never i itself).
    pub visible: Vec<Vec<bool>>,
}

impl House {
    /// Draws houses from `rng` until one meets every constraint (size, edge lengths, view
    /// sectors, connectivity, enough paths). Most first draws do.
    pub(crate) fn generate(rng: &mut ChaCha8Rng, scan: &str, objects: &[&'static str]) -> House {
        loop {
            if let Some(house) = try_generate(rng, scan, objects) {
                return house;
            }
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.viewpoints.len()
    }

    /// Euclidean distance between camera positions, as the loader measures edges.
    pub(crate) fn distance(&self, a: usize, b: usize) -> f64 {
        let (p, q) = (self.viewpoints[a].pos, self.viewpoints[b].pos);
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    }

    pub(crate) fn heading(&self, a: usize, b: usize) -> f64 {
        heading_between(self.viewpoints[a].pos, self.viewpoints[b].pos)
    }

    /// Dijkstra from `src` over the metric graph: distances and predecessors. O(n²), which is
    /// the fastest form for graphs of 40 nodes; ties keep the first predecessor found, so the
    /// result is deterministic.
    pub(crate) fn shortest_from(&self, src: usize) -> (Vec<f64>, Vec<Option<usize>>) {
        let n = self.len();
        let mut dist = vec![f64::INFINITY; n];
        let mut prev = vec![None; n];
        let mut done = vec![false; n];
        dist[src] = 0.0;
        loop {
            let mut best: Option<usize> = None;
            for v in 0..n {
                if !done[v] && dist[v].is_finite() && best.is_none_or(|b| dist[v] < dist[b]) {
                    best = Some(v);
                }
            }
            let Some(u) = best else { break };
            done[u] = true;
            for &v in &self.adj[u] {
                let nd = dist[u] + self.distance(u, v);
                if nd < dist[v] {
                    dist[v] = nd;
                    prev[v] = Some(u);
                }
            }
        }
        (dist, prev)
    }

    /// Every R2R-like path of the house: the shortest path between an ordered pair of
    /// viewpoints with 4–7 viewpoints and 7–15 m, ending at a viewpoint whose landmark object
    /// occurs nowhere else in the house (so "stop next to the fridge" names one place).
    /// Returned in (start, goal) order with their lengths.
    pub(crate) fn candidate_paths(&self) -> Vec<(Vec<usize>, f64)> {
        let mut object_count: BTreeMap<usize, usize> = BTreeMap::new();
        for vp in &self.viewpoints {
            *object_count.entry(vp.object).or_default() += 1;
        }
        let mut out = Vec::new();
        for start in 0..self.len() {
            let (dist, prev) = self.shortest_from(start);
            for goal in 0..self.len() {
                let d = dist[goal];
                if goal == start
                    || !(MIN_PATH_M..=MAX_PATH_M).contains(&d)
                    || object_count[&self.viewpoints[goal].object] != 1
                {
                    continue;
                }
                let mut path = vec![goal];
                let mut at = goal;
                while let Some(p) = prev[at] {
                    path.push(p);
                    at = p;
                }
                path.reverse();
                if (MIN_PATH_NODES..=MAX_PATH_NODES).contains(&path.len()) {
                    out.push((path, d));
                }
            }
        }
        out
    }
}

/// Binary space partition of the lattice into rooms of at most six viewpoints; long strips one
/// viewpoint wide are kept whole more often, and become hallways.
fn partition(r: Rect, rng: &mut ChaCha8Rng, out: &mut Vec<Rect>) {
    let area = r.area();
    let leaf = area <= 2
        || (area <= 6 && rng.gen_bool(0.45))
        || (r.w.min(r.h) == 1 && area <= 5 && rng.gen_bool(0.7));
    if leaf {
        out.push(r);
        return;
    }
    let split_x = if r.w == 1 {
        false
    } else if r.h == 1 {
        true
    } else if r.w != r.h {
        r.w > r.h
    } else {
        rng.gen_bool(0.5)
    };
    if split_x {
        let c = rng.gen_range(1..r.w);
        partition(Rect { w: c, ..r }, rng, out);
        partition(
            Rect {
                x: r.x + c,
                w: r.w - c,
                ..r
            },
            rng,
            out,
        );
    } else {
        let c = rng.gen_range(1..r.h);
        partition(Rect { h: c, ..r }, rng, out);
        partition(
            Rect {
                y: r.y + c,
                h: r.h - c,
                ..r
            },
            rng,
            out,
        );
    }
}

/// Whether the present cells of a `w`×`h` grid form one 4-connected component.
fn cells_connected(present: &[bool], w: usize, h: usize) -> bool {
    let Some(first) = present.iter().position(|&p| p) else {
        return false;
    };
    let mut seen = vec![false; present.len()];
    let mut stack = vec![first];
    seen[first] = true;
    while let Some(c) = stack.pop() {
        let (x, y) = (c % w, c / w);
        let mut next = Vec::with_capacity(4);
        if x > 0 {
            next.push(c - 1);
        }
        if x + 1 < w {
            next.push(c + 1);
        }
        if y > 0 {
            next.push(c - w);
        }
        if y + 1 < h {
            next.push(c + w);
        }
        for n in next {
            if present[n] && !seen[n] {
                seen[n] = true;
                stack.push(n);
            }
        }
    }
    present.iter().zip(&seen).all(|(p, s)| !p || *s)
}

/// Room kinds: strips one viewpoint wide and at least three long are hallways (at most two);
/// of the others the largest is the living room, then the kitchen, then a bedroom, the
/// smallest a bathroom, and the rest drawn from the remaining kinds (rare kinds at most once).
fn assign_kinds(rects: &[Rect], rng: &mut ChaCha8Rng) -> Vec<RoomKind> {
    let mut kinds: Vec<Option<RoomKind>> = vec![None; rects.len()];
    let mut hallways = 0;
    for (i, r) in rects.iter().enumerate() {
        if r.w.min(r.h) == 1 && r.w.max(r.h) >= 3 && hallways < 2 {
            kinds[i] = Some(RoomKind::Hallway);
            hallways += 1;
        }
    }
    let mut rest: Vec<usize> = (0..rects.len()).filter(|&i| kinds[i].is_none()).collect();
    rest.sort_by_key(|&i| (std::cmp::Reverse(rects[i].area()), i));
    let fixed = [RoomKind::LivingRoom, RoomKind::Kitchen, RoomKind::Bedroom];
    for (&i, &k) in rest.iter().zip(&fixed) {
        kinds[i] = Some(k);
    }
    if rest.len() > fixed.len() {
        kinds[*rest.last().expect("non-empty")] = Some(RoomKind::Bathroom);
    }
    let mut used_once: BTreeSet<RoomKind> = BTreeSet::new();
    let middle = if rest.len() > fixed.len() + 1 {
        &rest[fixed.len()..rest.len() - 1]
    } else {
        &[][..]
    };
    for &i in middle {
        let options: Vec<(RoomKind, u32)> = [
            (RoomKind::Bedroom, 3),
            (RoomKind::Bathroom, 1),
            (RoomKind::DiningRoom, 2),
            (RoomKind::Office, 2),
            (RoomKind::FamilyRoom, 1),
            (RoomKind::LaundryRoom, 1),
            (RoomKind::Closet, 1),
            (RoomKind::Entryway, 1),
        ]
        .into_iter()
        .filter(|(k, _)| match k {
            RoomKind::Bedroom | RoomKind::Bathroom => true,
            RoomKind::Closet => rects[i].area() <= 2,
            _ => !used_once.contains(k),
        })
        .collect();
        let total: u32 = options.iter().map(|(_, w)| w).sum();
        let mut draw = rng.gen_range(0..total);
        let mut pick = options[0].0;
        for (k, w) in &options {
            if draw < *w {
                pick = *k;
                break;
            }
            draw -= w;
        }
        used_once.insert(pick);
        kinds[i] = Some(pick);
    }
    kinds
        .into_iter()
        .map(|k| k.expect("every room has a kind"))
        .collect()
}

fn round4(v: f64) -> f64 {
    (v * 1e4).round() / 1e4
}

fn try_generate(rng: &mut ChaCha8Rng, scan: &str, objects: &[&'static str]) -> Option<House> {
    let w = rng.gen_range(4..=7usize);
    let h = rng.gen_range(4..=6usize);
    if !(MIN_VIEWPOINTS + 2..=MAX_VIEWPOINTS).contains(&(w * h)) {
        return None;
    }
    let mut rects = Vec::new();
    partition(Rect { x: 0, y: 0, w, h }, rng, &mut rects);

    // Sometimes drop a corner room, for L-shaped and irregular plans.
    let mut present = vec![true; w * h];
    if rng.gen_bool(0.35) {
        let corners = [(0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1)];
        let (cx, cy) = corners[rng.gen_range(0..corners.len())];
        let r = rects
            .iter()
            .position(|r| r.contains(cx, cy))
            .expect("the partition covers the lattice");
        let mut trial = present.clone();
        for (c, p) in trial.iter_mut().enumerate() {
            if rects[r].contains(c % w, c / w) {
                *p = false;
            }
        }
        if trial.iter().filter(|&&p| p).count() >= MIN_VIEWPOINTS && cells_connected(&trial, w, h) {
            present = trial;
            rects.remove(r);
        }
    }
    let room_of_cell: Vec<Option<usize>> = (0..w * h)
        .map(|c| {
            present[c]
                .then(|| rects.iter().position(|r| r.contains(c % w, c / w)))
                .flatten()
        })
        .collect();
    let kinds = assign_kinds(&rects, rng);

    // Viewpoints in lattice order (row by row).
    let mut vp_of_cell: Vec<Option<usize>> = vec![None; w * h];
    let mut cells = Vec::new();
    for (c, room) in room_of_cell.iter().enumerate() {
        if room.is_some() {
            vp_of_cell[c] = Some(cells.len());
            cells.push(c);
        }
    }
    let n = cells.len();
    if !(MIN_VIEWPOINTS..=MAX_VIEWPOINTS).contains(&n) {
        return None;
    }
    let room_of: Vec<usize> = cells
        .iter()
        .map(|&c| room_of_cell[c].expect("present"))
        .collect();

    // Room adjacencies: the lattice-neighbour pairs across each boundary.
    let mut boundaries: BTreeMap<(usize, usize), Vec<(usize, usize)>> = BTreeMap::new();
    let mut inner: Vec<(usize, usize)> = Vec::new();
    for (&c, a) in cells.iter().zip(0..) {
        let (x, y) = (c % w, c / w);
        let mut nexts = Vec::with_capacity(2);
        if x + 1 < w {
            nexts.push(c + 1);
        }
        if y + 1 < h {
            nexts.push(c + w);
        }
        for nc in nexts {
            let Some(b) = vp_of_cell[nc] else { continue };
            let (ra, rb) = (room_of[a], room_of[b]);
            if ra == rb {
                inner.push((a, b));
            } else {
                boundaries
                    .entry((ra.min(rb), ra.max(rb)))
                    .or_default()
                    .push((a, b));
            }
        }
    }

    // Doors: a random spanning tree of the room adjacency, plus extra doors (more often from
    // hallways, which in real houses open onto many rooms).
    let mut parent: Vec<usize> = (0..rects.len()).collect();
    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let mut pairs: Vec<(usize, usize)> = boundaries.keys().copied().collect();
    pairs.shuffle(rng);
    let mut doors: BTreeSet<(usize, usize)> = BTreeSet::new();
    let mut door_edges: Vec<(usize, usize)> = Vec::new();
    for (ra, rb) in pairs {
        let (fa, fb) = (find(&mut parent, ra), find(&mut parent, rb));
        let hallway = kinds[ra] == RoomKind::Hallway || kinds[rb] == RoomKind::Hallway;
        let open = if fa != fb {
            parent[fa] = fb;
            true
        } else {
            rng.gen_bool(if hallway { 0.5 } else { 0.2 })
        };
        if !open {
            continue;
        }
        doors.insert((ra, rb));
        let across = &boundaries[&(ra, rb)];
        let mut picks: Vec<usize> = (0..across.len()).collect();
        picks.shuffle(rng);
        let wide = across.len() >= 3 && rng.gen_bool(0.3);
        for &p in picks.iter().take(if wide { 2 } else { 1 }) {
            door_edges.push(across[p]);
        }
    }

    // Positions: jittered lattice, rotated and shifted as a whole.
    let theta = rng.gen_range(0.0..std::f64::consts::TAU);
    let (sin, cos) = theta.sin_cos();
    let (ox, oy) = (rng.gen_range(-30.0..30.0), rng.gen_range(-30.0..30.0));
    let positions: Vec<[f64; 3]> = cells
        .iter()
        .map(|&c| {
            let lx = (c % w) as f64 * SPACING + rng.gen_range(-JITTER..JITTER);
            let ly = (c / w) as f64 * SPACING + rng.gen_range(-JITTER..JITTER);
            let height = rng.gen_range(1.47..1.53);
            [
                round4(ox + cos * lx - sin * ly),
                round4(oy + sin * lx + cos * ly),
                round4(height),
            ]
        })
        .collect();
    let dist = |a: usize, b: usize| {
        let (p, q) = (positions[a], positions[b]);
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    };
    let sector = |a: usize, b: usize| view_sector(heading_between(positions[a], positions[b]));

    let mut adj: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); n];
    for &(a, b) in inner.iter().chain(&door_edges) {
        adj[a].insert(b);
        adj[b].insert(a);
    }
    // Diagonals inside rooms, when short enough and facing a view no other neighbour uses.
    for (&c, a) in cells.iter().zip(0..) {
        let (x, y) = (c % w, c / w);
        let mut diagonals = Vec::with_capacity(2);
        if x + 1 < w && y + 1 < h {
            diagonals.push(c + w + 1);
        }
        if x + 1 < w && y > 0 {
            diagonals.push(c + 1 - w);
        }
        for dc in diagonals {
            let Some(b) = vp_of_cell[dc] else { continue };
            if room_of[a] != room_of[b] || !(MIN_EDGE..=MAX_EDGE).contains(&dist(a, b)) {
                continue;
            }
            let (sab, sba) = (sector(a, b), sector(b, a));
            if adj[a].iter().any(|&o| sector(a, o) == sab)
                || adj[b].iter().any(|&o| sector(b, o) == sba)
            {
                continue;
            }
            adj[a].insert(b);
            adj[b].insert(a);
        }
    }

    // Check what construction should guarantee, and redraw on the rare miss.
    for a in 0..n {
        let mut sectors = BTreeSet::new();
        for &b in &adj[a] {
            let d = dist(a, b);
            let s = heading_between(positions[a], positions[b]) / (std::f64::consts::PI / 6.0);
            let frac = s - s.floor();
            if !(MIN_EDGE..=MAX_EDGE).contains(&d)
                || (frac - 0.5).abs() < SECTOR_MARGIN
                || !sectors.insert(sector(a, b))
            {
                return None;
            }
        }
    }
    let mut seen = vec![false; n];
    let mut stack = vec![0];
    seen[0] = true;
    while let Some(a) = stack.pop() {
        for &b in &adj[a] {
            if !seen[b] {
                seen[b] = true;
                stack.push(b);
            }
        }
    }
    if seen.iter().any(|s| !s) {
        return None;
    }

    let visible: Vec<Vec<bool>> = (0..n)
        .map(|a| {
            (0..n)
                .map(|b| {
                    let (ra, rb) = (room_of[a], room_of[b]);
                    a != b
                        && (ra == rb || doors.contains(&(ra.min(rb), ra.max(rb))))
                        && dist(a, b) <= VISIBLE_RANGE
                })
                .collect()
        })
        .collect();

    // Landmarks: each viewpoint takes an object of its room's kind not yet used in the house,
    // then a generic one, so most objects are unique and can name a goal.
    let mut used: BTreeSet<usize> = BTreeSet::new();
    let mut object_of = vec![0usize; n];
    for (room, kind) in kinds.iter().enumerate() {
        let own: Vec<usize> = kind
            .objects()
            .iter()
            .map(|o| object_index(objects, o))
            .collect();
        let generic: Vec<usize> = GENERIC_OBJECTS
            .iter()
            .map(|o| object_index(objects, o))
            .collect();
        for a in (0..n).filter(|&a| room_of[a] == room) {
            let fresh_own: Vec<usize> = own.iter().copied().filter(|o| !used.contains(o)).collect();
            let fresh_generic: Vec<usize> = generic
                .iter()
                .copied()
                .filter(|o| !used.contains(o))
                .collect();
            let pool = if !fresh_own.is_empty() {
                fresh_own
            } else if !fresh_generic.is_empty() {
                fresh_generic
            } else {
                own.clone()
            };
            let o = *pool.choose(rng).expect("room kinds have objects");
            used.insert(o);
            object_of[a] = o;
        }
    }

    let viewpoints = (0..n)
        .map(|a| {
            let digest = Sha256::digest(format!("{scan}/{a}").as_bytes());
            Viewpoint {
                id: hex::encode(digest)[..32].to_string(),
                room: room_of[a],
                pos: positions[a],
                object: object_of[a],
            }
        })
        .collect();
    let house = House {
        scan: scan.to_string(),
        rooms: kinds.into_iter().map(|kind| Room { kind }).collect(),
        viewpoints,
        adj: adj.into_iter().map(|s| s.into_iter().collect()).collect(),
        visible,
    };
    (house.candidate_paths().len() >= MIN_CANDIDATE_PATHS).then_some(house)
}
