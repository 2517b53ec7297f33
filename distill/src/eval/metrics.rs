//! R2R's navigation metrics, per episode and averaged over a split.
//!
//! With `d` the shortest-path distance on the navigation graph, `P = p₀ … pₙ` the agent's
//! trajectory (consecutive repeats removed), `R = r₀ … rₘ` the reference path, `g = rₘ`:
//!
//! | metric | definition | upstream |
//! |---|---|---|
//! | NE  | `d(pₙ, g)` | `eval.py`: `nav_errors` |
//! | SR  | `NE < 3` | `eval.py`: `error_margin = 3.0`, strict `<` |
//! | OSR | `minᵢ d(pᵢ, g) < 3` | `eval.py`: `_get_nearest`, `oracle_errors` |
//! | TL  | `Σᵢ d(pᵢ, pᵢ₊₁)` | `eval.py`: `trajectory_lengths` |
//! | SPL | `SR · d(r₀, g) / max(TL, d(r₀, g), 0.01)` | `eval.py`: `sp / max(length, sp)`; DUET adds the 0.01 floor |
//! | nDTW | `exp(−DTW(P, R) / (3·|R|))`, DTW cost `d(pᵢ, rⱼ)` | DUET `cal_dtw` |
//! | sDTW | `SR · nDTW` | DUET `cal_dtw(…, success)` |
//!
//! Where the two upstream evaluators differ:
//! - SPL's shortest length: `eval.py` takes `d(start, goal)`, DUET the length of the reference
//!   path. On R2R they agree (reference paths are shortest paths); we take `d(start, goal)`, as
//!   `eval.py` and the SPL paper do. The 0.01 floor only matters when start = goal, where
//!   `eval.py` would divide 0 by 0; with it such an episode scores SPL 0, as in DUET.
//! - Repeated viewpoints: a submission in R2R's format repeats a viewpoint whenever the agent
//!   only turns or tilts. NE, OSR and TL are unchanged by repeats (`d(p, p) = 0`); DTW is not,
//!   and DUET scores paths of viewpoints, which never repeat — so repeats count once.
//! - `eval.py` scores exactly three instructions per path (`range(3)`); we score every
//!   instruction the annotations hold (R2R's train split has a few paths with four).

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::submission::TrajectoryRecord;
use super::{EvalError, Reference};
use crate::env::NavGraph;

/// The success radius in metres: an episode succeeds when it stops closer than this to the goal.
pub const ERROR_MARGIN: f64 = 3.0;

/// DUET's floor on SPL's denominator, so an episode whose start is its goal does not divide 0 by 0.
const SPL_FLOOR: f64 = 0.01;

/// How many missing instr_ids an error lists.
const MISSING_LISTED: usize = 5;

/// All metrics of one trajectory against one reference path.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathScore {
    /// Navigation error: distance from the final viewpoint to the goal, metres.
    pub ne: f64,
    /// `ne < 3`.
    pub success: bool,
    /// Distance to the goal from the trajectory's closest viewpoint, metres.
    pub oracle_error: f64,
    /// `oracle_error < 3`.
    pub oracle_success: bool,
    /// Trajectory length, metres.
    pub tl: f64,
    /// Shortest-path distance from the start to the goal, metres.
    pub shortest: f64,
    pub spl: f64,
    /// Dynamic-time-warping distance to the reference path (unnormalised), metres.
    pub dtw: f64,
    pub ndtw: f64,
    pub sdtw: f64,
    /// Moves between viewpoints (repeats removed).
    pub steps: usize,
}

/// The score of one episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeScore {
    pub instr_id: String,
    #[serde(flatten)]
    pub score: PathScore,
}

/// Means over episodes; rates (SR, OSR, SPL, nDTW, sDTW) are fractions in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: usize,
    pub ne: f64,
    pub sr: f64,
    pub osr: f64,
    pub spl: f64,
    pub tl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
}

impl Summary {
    /// The same numbers as an evaluation reports them to the server.
    pub fn scores(&self) -> icod_api::evaluation::Scores {
        icod_api::evaluation::Scores {
            episodes: self.episodes as i64,
            sr: self.sr,
            spl: self.spl,
            ne: self.ne,
            osr: self.osr,
            tl: self.tl,
            ndtw: self.ndtw,
            sdtw: self.sdtw,
        }
    }

    /// Means of the scores, in their order; `None` when there are none.
    pub fn of<'a>(scores: impl IntoIterator<Item = &'a PathScore>) -> Option<Summary> {
        let mut s = Summary {
            episodes: 0,
            ne: 0.0,
            sr: 0.0,
            osr: 0.0,
            spl: 0.0,
            tl: 0.0,
            ndtw: 0.0,
            sdtw: 0.0,
        };
        for p in scores {
            s.episodes += 1;
            s.ne += p.ne;
            s.sr += f64::from(u8::from(p.success));
            s.osr += f64::from(u8::from(p.oracle_success));
            s.spl += p.spl;
            s.tl += p.tl;
            s.ndtw += p.ndtw;
            s.sdtw += p.sdtw;
        }
        if s.episodes == 0 {
            return None;
        }
        let n = s.episodes as f64;
        for v in [
            &mut s.ne,
            &mut s.sr,
            &mut s.osr,
            &mut s.spl,
            &mut s.tl,
            &mut s.ndtw,
            &mut s.sdtw,
        ] {
            *v /= n;
        }
        Some(s)
    }
}

/// Per-episode scores (in annotation order) and their means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub summary: Summary,
    pub episodes: Vec<EpisodeScore>,
}

/// Which episodes must have a trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Coverage {
    /// Every episode of the references, as R2R's `eval.py` demands; a missing one is an error.
    All,
    /// Only the episodes the submission holds (e.g. scoring a subset during training).
    Submitted,
}

/// Scores trajectories (node indices of `graph`) against a reference path.
///
/// `trajectory` may repeat a viewpoint consecutively (the agent turned in place); repeats count
/// once. It is not checked here — [`evaluate`] checks that it starts at the reference's start
/// and only moves between adjacent viewpoints.
///
/// # Panics
/// If `reference` or `trajectory` is empty.
pub fn score_path(graph: &NavGraph, reference: &[usize], trajectory: &[usize]) -> PathScore {
    assert!(!reference.is_empty(), "empty reference path");
    assert!(!trajectory.is_empty(), "empty trajectory");
    let mut path: Vec<usize> = trajectory.to_vec();
    path.dedup();
    let start = reference[0];
    let goal = *reference.last().expect("non-empty");

    let ne = graph.distance(*path.last().expect("non-empty"), goal);
    let success = ne < ERROR_MARGIN;
    let oracle_error = path
        .iter()
        .map(|&p| graph.distance(p, goal))
        .fold(f64::INFINITY, f64::min);
    let oracle_success = oracle_error < ERROR_MARGIN;
    let tl: f64 = path.windows(2).map(|w| graph.distance(w[0], w[1])).sum();
    let shortest = graph.distance(start, goal);
    let spl = if success {
        shortest / tl.max(shortest).max(SPL_FLOOR)
    } else {
        0.0
    };
    let dtw = dtw(graph, &path, reference);
    let ndtw = (-dtw / (ERROR_MARGIN * reference.len() as f64)).exp();
    let sdtw = if success { ndtw } else { 0.0 };
    PathScore {
        ne,
        success,
        oracle_error,
        oracle_success,
        tl,
        shortest,
        spl,
        dtw,
        ndtw,
        sdtw,
        steps: path.len() - 1,
    }
}

/// Dynamic time warping between two viewpoint sequences with shortest-path distance as the
/// cost of matching `pᵢ` with `rⱼ`: the cheapest monotone alignment that matches both ends.
fn dtw(graph: &NavGraph, prediction: &[usize], reference: &[usize]) -> f64 {
    let m = reference.len();
    // Row i of the (|P|+1) × (|R|+1) table, two rows at a time.
    let mut prev = vec![f64::INFINITY; m + 1];
    prev[0] = 0.0;
    let mut row = vec![f64::INFINITY; m + 1];
    for &p in prediction {
        row[0] = f64::INFINITY;
        for j in 1..=m {
            let best = prev[j].min(row[j - 1]).min(prev[j - 1]);
            row[j] = graph.distance(p, reference[j - 1]) + best;
        }
        std::mem::swap(&mut prev, &mut row);
    }
    prev[m]
}

/// Checks a submitted trajectory against its episode and turns it into node indices.
fn trajectory_nodes(
    graph: &NavGraph,
    reference: &Reference,
    record: &TrajectoryRecord,
) -> Result<Vec<usize>, EvalError> {
    let id = || reference.instr_id.clone();
    let first = record
        .trajectory
        .first()
        .ok_or_else(|| EvalError::EmptyTrajectory { instr_id: id() })?;
    if first.viewpoint != reference.start() {
        return Err(EvalError::WrongStart {
            instr_id: id(),
            expected: reference.start().to_string(),
            found: first.viewpoint.clone(),
        });
    }
    let mut nodes: Vec<usize> = Vec::with_capacity(record.trajectory.len());
    for (step, pose) in record.trajectory.iter().enumerate() {
        let node = graph
            .node(&pose.viewpoint)
            .ok_or_else(|| EvalError::UnknownViewpoint {
                instr_id: id(),
                scan: reference.scan.clone(),
                step,
                viewpoint: pose.viewpoint.clone(),
            })?;
        if let Some(&last) = nodes.last() {
            if last != node && !graph.are_adjacent(last, node) {
                return Err(EvalError::NonAdjacent {
                    instr_id: id(),
                    scan: reference.scan.clone(),
                    step,
                    from: graph.viewpoint(last).id.clone(),
                    to: pose.viewpoint.clone(),
                });
            }
        }
        nodes.push(node);
    }
    Ok(nodes)
}

/// The reference path as node indices, and a check that its goal is reachable.
fn reference_nodes(graph: &NavGraph, reference: &Reference) -> Result<Vec<usize>, EvalError> {
    let nodes = reference
        .path
        .iter()
        .map(|vp| {
            graph.node(vp).ok_or_else(|| EvalError::BadReference {
                instr_id: reference.instr_id.clone(),
                scan: reference.scan.clone(),
                viewpoint: vp.clone(),
            })
        })
        .collect::<Result<Vec<usize>, EvalError>>()?;
    if nodes.is_empty() {
        return Err(EvalError::EmptyReference {
            instr_id: reference.instr_id.clone(),
        });
    }
    let (start, goal) = (nodes[0], nodes[nodes.len() - 1]);
    if !graph.distance(start, goal).is_finite() {
        return Err(EvalError::Unreachable {
            instr_id: reference.instr_id.clone(),
            scan: reference.scan.clone(),
            from: reference.start().to_string(),
            goal: reference.goal().to_string(),
        });
    }
    Ok(nodes)
}

/// Scores a submission against the references, as R2R's evaluation does.
///
/// Errors (each naming the instr_id): a trajectory for an episode the references lack, two
/// trajectories for one episode, an empty trajectory, one that does not start at the episode's
/// start, names a viewpoint the scan's graph lacks or jumps between viewpoints that are not
/// adjacent; with [`Coverage::All`], an episode without a trajectory.
pub fn evaluate(
    references: &[Reference],
    graphs: &BTreeMap<String, Arc<NavGraph>>,
    trajectories: &[TrajectoryRecord],
    coverage: Coverage,
) -> Result<Evaluation, EvalError> {
    let index: HashMap<&str, usize> = references
        .iter()
        .enumerate()
        .map(|(i, r)| (r.instr_id.as_str(), i))
        .collect();
    let mut assigned: Vec<Option<&TrajectoryRecord>> = vec![None; references.len()];
    for record in trajectories {
        let &i = index
            .get(record.instr_id.as_str())
            .ok_or_else(|| EvalError::UnknownInstrId {
                instr_id: record.instr_id.clone(),
            })?;
        if assigned[i].replace(record).is_some() {
            return Err(EvalError::DuplicateTrajectory {
                instr_id: record.instr_id.clone(),
            });
        }
    }
    if coverage == Coverage::All {
        let missing: Vec<&str> = references
            .iter()
            .zip(&assigned)
            .filter(|(_, a)| a.is_none())
            .map(|(r, _)| r.instr_id.as_str())
            .collect();
        if !missing.is_empty() {
            return Err(EvalError::MissingTrajectories {
                missing: missing.len(),
                total: references.len(),
                first: missing
                    .iter()
                    .take(MISSING_LISTED)
                    .map(|s| s.to_string())
                    .collect(),
            });
        }
    }

    let mut episodes = Vec::with_capacity(trajectories.len());
    for (reference, record) in references.iter().zip(&assigned) {
        let Some(record) = record else { continue };
        let graph = graphs
            .get(&reference.scan)
            .ok_or_else(|| EvalError::UnknownScan {
                instr_id: reference.instr_id.clone(),
                scan: reference.scan.clone(),
            })?;
        let ref_nodes = reference_nodes(graph, reference)?;
        let nodes = trajectory_nodes(graph, reference, record)?;
        episodes.push(EpisodeScore {
            instr_id: reference.instr_id.clone(),
            score: score_path(graph, &ref_nodes, &nodes),
        });
    }
    let summary =
        Summary::of(episodes.iter().map(|e| &e.score)).ok_or(EvalError::NothingToEvaluate)?;
    Ok(Evaluation { summary, episodes })
}

#[cfg(test)]
mod tests;
