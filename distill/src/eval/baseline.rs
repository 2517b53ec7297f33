//! The baseline agents of the R2R release, on the navigation graph:
//!
//! - **stop** stays at the start: the trajectory is the start pose alone.
//! - **random** is a seeded random walk. At each step it chooses uniformly among the
//!   navigable neighbours of its viewpoint *and* stopping (k neighbours → k + 1 options, each
//!   with probability 1/(k + 1)); it stops when it draws "stop" or after
//!   [`RANDOM_MAX_MOVES`] moves. Each episode has its own ChaCha8 stream, seeded from
//!   sha256(seed, instr_id), so an episode's walk depends only on the seed, its instr_id and
//!   the graph — not on which other episodes are scored or in which order. Neighbours are
//!   taken in the graph's order (the order of the connectivity file). R2R's own `RandomAgent`
//!   turns a random amount and walks straight for five steps in the simulator's discrete
//!   action space; on a graph without a camera, a uniform walk is the faithful analogue.
//! - **shortest** follows the next hop of a shortest path to the goal until it is there: the
//!   expert, which must score SR = SPL = 1 and NE = 0.
//!
//! Poses: the start pose has the episode's heading; after each move the agent faces the
//! direction it moved in (heading towards the new viewpoint), always at elevation 0.

use std::collections::BTreeMap;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};

use super::submission::{Pose, TrajectoryRecord};
use super::{EvalError, Reference};
use crate::env::NavGraph;

/// The random walk's move budget.
pub const RANDOM_MAX_MOVES: usize = 15;

/// A baseline agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    Stop,
    Random { seed: u64 },
    Shortest,
}

impl Baseline {
    pub fn name(&self) -> &'static str {
        match self {
            Baseline::Stop => "stop",
            Baseline::Random { .. } => "random",
            Baseline::Shortest => "shortest",
        }
    }
}

/// Trajectories of a baseline agent for each reference, in order.
pub fn run_baseline(
    agent: Baseline,
    references: &[Reference],
    graphs: &BTreeMap<String, Arc<NavGraph>>,
) -> Result<Vec<TrajectoryRecord>, EvalError> {
    references
        .iter()
        .map(|r| {
            let graph = graphs.get(&r.scan).ok_or_else(|| EvalError::UnknownScan {
                instr_id: r.instr_id.clone(),
                scan: r.scan.clone(),
            })?;
            baseline_trajectory(agent, r, graph)
        })
        .collect()
}

/// The trajectory of a baseline agent in one episode.
pub fn baseline_trajectory(
    agent: Baseline,
    reference: &Reference,
    graph: &NavGraph,
) -> Result<TrajectoryRecord, EvalError> {
    let lookup = |vp: &str| {
        graph.node(vp).ok_or_else(|| EvalError::BadReference {
            instr_id: reference.instr_id.clone(),
            scan: reference.scan.clone(),
            viewpoint: vp.to_string(),
        })
    };
    let start = lookup(reference.start())?;
    let mut trajectory = vec![Pose::new(reference.start(), reference.heading, 0.0)];
    let step_to = |trajectory: &mut Vec<Pose>, at: usize, nb_index: usize| -> usize {
        let nb = &graph.neighbours(at)[nb_index];
        trajectory.push(Pose::new(&graph.viewpoint(nb.node).id, nb.heading, 0.0));
        nb.node
    };
    match agent {
        Baseline::Stop => {}
        Baseline::Random { seed } => {
            let mut rng = episode_rng(seed, &reference.instr_id);
            let mut at = start;
            for _ in 0..RANDOM_MAX_MOVES {
                let k = graph.neighbours(at).len();
                let choice = rng.gen_range(0..=k);
                if choice == k {
                    break;
                }
                at = step_to(&mut trajectory, at, choice);
            }
        }
        Baseline::Shortest => {
            let goal = lookup(reference.goal())?;
            if !graph.distance(start, goal).is_finite() {
                return Err(EvalError::Unreachable {
                    instr_id: reference.instr_id.clone(),
                    scan: reference.scan.clone(),
                    from: reference.start().to_string(),
                    goal: reference.goal().to_string(),
                });
            }
            let mut at = start;
            while let Some(hop) = graph.next_hop(at, goal) {
                let nb_index = graph
                    .neighbours(at)
                    .iter()
                    .position(|nb| nb.node == hop)
                    .expect("a next hop is a neighbour");
                at = step_to(&mut trajectory, at, nb_index);
            }
        }
    }
    Ok(TrajectoryRecord {
        instr_id: reference.instr_id.clone(),
        trajectory,
    })
}

/// The random walk's stream for one episode: ChaCha8 seeded with sha256(tag, seed, instr_id).
fn episode_rng(seed: u64, instr_id: &str) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(b"icod random baseline\0");
    h.update(seed.to_le_bytes());
    h.update(instr_id.as_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::graph::ConnectivityEntry;
    use crate::eval::{evaluate, Coverage};

    /// A 3 × 3 grid of viewpoints 2 m apart, 4-connected.
    fn grid() -> NavGraph {
        let n: i32 = 9;
        let entries: Vec<ConnectivityEntry> = (0..n)
            .map(|i| {
                let (x, y) = (f64::from(i % 3) * 2.0, f64::from(i / 3) * 2.0);
                let unobstructed = (0..n)
                    .map(|j| {
                        let (dx, dy) = (i % 3 - j % 3, i / 3 - j / 3);
                        dx.abs() + dy.abs() == 1
                    })
                    .collect();
                ConnectivityEntry::at(format!("v{i}"), [x, y, 0.0], true, unobstructed)
            })
            .collect();
        NavGraph::from_entries("grid", &entries).unwrap()
    }

    fn setup() -> (Vec<Reference>, BTreeMap<String, Arc<NavGraph>>) {
        let refs = (0..20)
            .map(|i| Reference {
                instr_id: format!("{i}_0"),
                scan: "grid".into(),
                path: vec![
                    "v0".into(),
                    "v1".into(),
                    "v2".into(),
                    "v5".into(),
                    "v8".into(),
                ],
                heading: 0.5,
            })
            .collect();
        (
            refs,
            BTreeMap::from([("grid".to_string(), Arc::new(grid()))]),
        )
    }

    #[test]
    fn stop_stays_at_start() {
        let (refs, graphs) = setup();
        let t = run_baseline(Baseline::Stop, &refs, &graphs).unwrap();
        assert!(t
            .iter()
            .all(|r| r.trajectory == vec![Pose::new("v0", 0.5, 0.0)]));
        let ev = evaluate(&refs, &graphs, &t, Coverage::All).unwrap();
        assert_eq!(ev.summary.sr, 0.0);
        assert!((ev.summary.ne - 8.0).abs() < 1e-12);
    }

    #[test]
    fn shortest_reaches_goal_optimally() {
        let (refs, graphs) = setup();
        let t = run_baseline(Baseline::Shortest, &refs, &graphs).unwrap();
        assert_eq!(t[0].trajectory.len(), 5);
        assert_eq!(t[0].trajectory.last().unwrap().viewpoint, "v8");
        let s = evaluate(&refs, &graphs, &t, Coverage::All).unwrap().summary;
        assert_eq!((s.sr, s.spl, s.ne, s.osr), (1.0, 1.0, 0.0, 1.0));
        assert!((s.tl - 8.0).abs() < 1e-12);
    }

    #[test]
    fn random_is_seeded_valid_and_bounded() {
        let (refs, graphs) = setup();
        let a = run_baseline(Baseline::Random { seed: 7 }, &refs, &graphs).unwrap();
        let b = run_baseline(Baseline::Random { seed: 7 }, &refs, &graphs).unwrap();
        let c = run_baseline(Baseline::Random { seed: 8 }, &refs, &graphs).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        // Episodes differ from each other, and an episode's walk does not depend on the others.
        assert!(a.iter().any(|r| r.trajectory != a[0].trajectory));
        let alone = run_baseline(Baseline::Random { seed: 7 }, &refs[3..4], &graphs).unwrap();
        assert_eq!(alone[0], a[3]);
        assert!(a.iter().all(|r| r.trajectory.len() <= RANDOM_MAX_MOVES + 1));
        // Valid: evaluation checks every move is along an edge.
        evaluate(&refs, &graphs, &a, Coverage::All).unwrap();
    }
}
