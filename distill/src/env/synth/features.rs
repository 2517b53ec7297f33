//! Panoramic view features that say what lies in each direction.
//!
//! Real R2R features are CLIP or ResNet embeddings of 36 views; what makes them useful to an
//! agent is that the view facing a neighbour shows what is there. Here that is built in
//! directly: every room kind and object kind has a fixed random unit vector per dataset (drawn
//! from the seed, shared by train and unseen houses, so what an agent learns transfers), each
//! room and object instance perturbs its kind's vector a little (a sofa is not the same sofa in
//! every house), and a view is a weighted sum of the vectors of what it sees plus Gaussian noise.
//!
//! Views follow the Matterport/DUET convention: index `row * 12 + k`, rows 0 = looking down
//! (−30°), 1 = level, 2 = up (+30°); `k` is the absolute heading `k · 30°`, clockwise from +y.
//! A neighbour at heading `h` shows in level view `12 + round(h / 30°) mod 12`, exactly the
//! view the loader picks for it.
//!
//! - level row (strongest): each graph neighbour in the sector shows its room and its landmark
//!   object at full weight; viewpoints farther away in line of sight show at a weight falling
//!   with distance (so a direction "leads to the kitchen" before the kitchen is adjacent);
//!   empty sectors show a wall; the current room shows faintly everywhere;
//! - down row: what is right here, the viewpoint's own landmark and room (so an agent can tell
//!   it stands next to the fridge it was told to stop at);
//! - up row: the room that lies that way, or a wall, over the current room.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::house::House;
use super::view_sector;

/// Views per viewpoint: 12 headings × 3 elevations.
pub(crate) const VIEWS: usize = 36;
const HEADINGS: usize = 12;

/// Weight of a graph neighbour's room and object in the level view facing it.
const NEIGHBOUR: f32 = 1.0;
/// Weight of a farther visible viewpoint at [`REFERENCE_DISTANCE`]; it falls as 1/distance.
const FAR: f32 = 0.45;
const REFERENCE_DISTANCE: f64 = 2.25;
/// Weight of the current room in every level view.
const CURRENT_ROOM: f32 = 0.3;
/// Weight of the wall vector in level views that see nothing.
const WALL: f32 = 0.8;
/// Down row: the viewpoint's own landmark object and room.
const HERE_OBJECT: f32 = 0.8;
const HERE_ROOM: f32 = 0.4;
/// Up row: the current room, the neighbouring room that way, or a wall.
const UP_ROOM: f32 = 0.5;
const UP_WALL: f32 = 0.4;
/// Size of an instance's deviation from its kind's unit vector (cosine ≈ 0.94).
const INSTANCE: f32 = 0.35;

/// The per-dataset type vectors: one unit vector per room kind, per object kind, and a wall.
#[derive(Clone, Debug)]
pub(crate) struct TypeVectors {
    pub rooms: Vec<Vec<f32>>,
    pub objects: Vec<Vec<f32>>,
    pub wall: Vec<f32>,
}

impl TypeVectors {
    pub(crate) fn draw(rng: &mut ChaCha8Rng, dim: usize, rooms: usize, objects: usize) -> Self {
        TypeVectors {
            rooms: (0..rooms).map(|_| unit(rng, dim)).collect(),
            objects: (0..objects).map(|_| unit(rng, dim)).collect(),
            wall: unit(rng, dim),
        }
    }

    pub(crate) fn dim(&self) -> usize {
        self.wall.len()
    }
}

fn normalise(v: Vec<f64>) -> Vec<f32> {
    let norm = v
        .iter()
        .map(|x| x * x)
        .sum::<f64>()
        .sqrt()
        .max(f64::MIN_POSITIVE);
    v.into_iter().map(|x| (x / norm) as f32).collect()
}

fn unit(rng: &mut ChaCha8Rng, dim: usize) -> Vec<f32> {
    normalise((0..dim).map(|_| rng.sample(StandardNormal)).collect())
}

fn perturb(v: &[f32], rng: &mut ChaCha8Rng) -> Vec<f32> {
    let d = unit(rng, v.len());
    normalise(
        v.iter()
            .zip(&d)
            .map(|(a, b)| f64::from(*a) + f64::from(INSTANCE * b))
            .collect(),
    )
}

fn add(out: &mut [f32], weight: f32, x: &[f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o += weight * v;
    }
}

/// The (36 × dim) features of every viewpoint of `house`, row-major, in viewpoint order.
pub(crate) fn house_features(
    house: &House,
    types: &TypeVectors,
    noise: f32,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<f32>> {
    let dim = types.dim();
    let room_vecs: Vec<Vec<f32>> = house
        .rooms
        .iter()
        .map(|r| perturb(&types.rooms[r.kind.index()], rng))
        .collect();
    let object_vecs: Vec<Vec<f32>> = house
        .viewpoints
        .iter()
        .map(|vp| perturb(&types.objects[vp.object], rng))
        .collect();
    let mut out = Vec::with_capacity(house.len());
    for v in 0..house.len() {
        let here_room = &room_vecs[house.viewpoints[v].room];
        let mut near: Vec<Vec<usize>> = vec![Vec::new(); HEADINGS];
        let mut far: Vec<Vec<(usize, f32)>> = vec![Vec::new(); HEADINGS];
        for u in 0..house.len() {
            let sector = view_sector(house.heading(v, u));
            if house.adj[v].binary_search(&u).is_ok() {
                near[sector].push(u);
            } else if house.visible[v][u] {
                let w = FAR * (REFERENCE_DISTANCE / house.distance(v, u)).min(1.0) as f32;
                far[sector].push((u, w));
            }
        }
        let mut feat = vec![0f32; VIEWS * dim];
        for k in 0..HEADINGS {
            let down = &mut feat[k * dim..(k + 1) * dim];
            add(down, HERE_OBJECT, &object_vecs[v]);
            add(down, HERE_ROOM, here_room);

            let level = &mut feat[(HEADINGS + k) * dim..(HEADINGS + k + 1) * dim];
            add(level, CURRENT_ROOM, here_room);
            for &u in &near[k] {
                add(level, NEIGHBOUR, &room_vecs[house.viewpoints[u].room]);
                add(level, NEIGHBOUR, &object_vecs[u]);
            }
            for &(u, w) in &far[k] {
                add(level, w, &room_vecs[house.viewpoints[u].room]);
                add(level, w, &object_vecs[u]);
            }
            if near[k].is_empty() && far[k].is_empty() {
                add(level, WALL, &types.wall);
            }

            let up = &mut feat[(2 * HEADINGS + k) * dim..(2 * HEADINGS + k + 1) * dim];
            add(up, UP_ROOM, here_room);
            match near[k].first() {
                Some(&u) => add(up, UP_ROOM, &room_vecs[house.viewpoints[u].room]),
                None => add(up, UP_WALL, &types.wall),
            }
        }
        for x in &mut feat {
            let g: f32 = rng.sample(StandardNormal);
            *x += noise * g;
        }
        out.push(feat);
    }
    out
}
