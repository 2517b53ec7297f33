//! R2R evaluation: the metrics of Room-to-Room exactly as its own evaluation computes them,
//! R2R submission files, and the three baseline agents of the original R2R release.
//!
//! The definitions follow the Matterport3D Simulator's `tasks/R2R/eval.py` (NE, SR, OSR, TL,
//! SPL, the 3 m success radius, the adjacency check) and VLN-DUET's `r2r/env.py`
//! (`_eval_item`, `cal_dtw`: nDTW, sDTW and the 0.01 m floor in SPL's denominator). See
//! [`metrics`] for each formula and where the two upstream evaluators differ.
//!
//! Distances are always shortest-path distances on the navigation graph
//! ([`NavGraph::distance`](crate::env::NavGraph::distance)), as R2R takes them from
//! `networkx.all_pairs_dijkstra_path_length`.

pub mod baseline;
pub mod metrics;
pub mod submission;

use std::path::PathBuf;

use crate::env::{EnvError, Episode, PathRecord};

pub use baseline::{run_baseline, Baseline, RANDOM_MAX_MOVES};
pub use metrics::{
    evaluate, score_path, Coverage, EpisodeScore, Evaluation, PathScore, Summary, ERROR_MARGIN,
};
pub use submission::{
    parse_submission, read_submission, to_json, write_submission, Pose, TrajectoryRecord,
};

/// The ground truth of one episode: what evaluation and the baseline agents need of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// `"{path_id}_{j}"`.
    pub instr_id: String,
    pub scan: String,
    /// The reference path, start first, goal last.
    pub path: Vec<String>,
    /// Initial heading at the start, radians.
    pub heading: f64,
}

impl Reference {
    pub fn start(&self) -> &str {
        &self.path[0]
    }

    pub fn goal(&self) -> &str {
        self.path.last().expect("reference paths are non-empty")
    }
}

impl From<&Episode> for Reference {
    fn from(e: &Episode) -> Self {
        Reference {
            instr_id: e.instr_id.clone(),
            scan: e.scan.clone(),
            path: e.path.clone(),
            heading: e.heading,
        }
    }
}

/// One reference per instruction of each path, `instr_id = "{path_id}_{j}"`, in file order —
/// the same episodes [`crate::env::dataset::episodes`] makes, without tokenizing anything.
pub fn references(records: &[PathRecord]) -> Vec<Reference> {
    records
        .iter()
        .flat_map(|r| {
            (0..r.instructions.len()).map(move |j| Reference {
                instr_id: format!("{}_{j}", r.path_id),
                scan: r.scan.clone(),
                path: r.path.clone(),
                heading: r.heading,
            })
        })
        .collect()
}

/// The references of a dataset split.
pub fn episode_references(episodes: &[Episode]) -> Vec<Reference> {
    episodes.iter().map(Reference::from).collect()
}

/// Everything that can make a set of trajectories unscorable. Each names the episode.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: malformed submission JSON at line {line}, column {column}: {message}")]
    Json {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("instr_id {instr_id}: no such episode in the annotations")]
    UnknownInstrId { instr_id: String },
    #[error("instr_id {instr_id}: more than one trajectory")]
    DuplicateTrajectory { instr_id: String },
    #[error("instr_id {instr_id}: the trajectory is empty (it must at least hold the start)")]
    EmptyTrajectory { instr_id: String },
    #[error("instr_id {instr_id}: the trajectory starts at {found}, but the episode starts at {expected}")]
    WrongStart {
        instr_id: String,
        expected: String,
        found: String,
    },
    #[error("instr_id {instr_id}: step {step} names viewpoint {viewpoint}, which the graph of scan {scan} lacks")]
    UnknownViewpoint {
        instr_id: String,
        scan: String,
        step: usize,
        viewpoint: String,
    },
    #[error("instr_id {instr_id}: step {step} jumps from {from} to {to}, which are not adjacent in the graph of scan {scan}")]
    NonAdjacent {
        instr_id: String,
        scan: String,
        step: usize,
        from: String,
        to: String,
    },
    #[error("instr_id {instr_id}: the reference path goes through viewpoint {viewpoint}, which the graph of scan {scan} lacks")]
    BadReference {
        instr_id: String,
        scan: String,
        viewpoint: String,
    },
    #[error("instr_id {instr_id}: the reference path is empty")]
    EmptyReference { instr_id: String },
    #[error("instr_id {instr_id}: no navigation graph for scan {scan}")]
    UnknownScan { instr_id: String, scan: String },
    #[error("instr_id {instr_id}: the goal {goal} cannot be reached from {from} in scan {scan}")]
    Unreachable {
        instr_id: String,
        scan: String,
        from: String,
        goal: String,
    },
    #[error("no trajectory for {missing} of {total} episodes: instr_id {}{}", .first.join(", "), if *.missing > .first.len() { ", …" } else { "" })]
    MissingTrajectories {
        missing: usize,
        total: usize,
        /// The first few missing instr_ids, in annotation order.
        first: Vec<String>,
    },
    #[error("nothing to evaluate: no episode has a trajectory")]
    NothingToEvaluate,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::dataset::{load_graphs, read_annotations};
    use crate::r2r_data::vendored_r2r as real_r2r;

    #[test]
    fn references_follow_instructions() {
        let records = read_annotations(&real_r2r().join("R2R_val_unseen.json")).unwrap();
        let refs = references(&records);
        assert_eq!(refs.len(), 2349);
        assert_eq!(refs[0].instr_id, format!("{}_0", records[0].path_id));
        assert_eq!(refs[2].instr_id, format!("{}_2", records[0].path_id));
        assert_eq!(refs[3].path, records[1].path);
    }

    #[test]
    fn baselines_on_real_val_unseen() {
        let dir = real_r2r();
        let records = read_annotations(&dir.join("R2R_val_unseen.json")).unwrap();
        let graphs = load_graphs(
            &dir.join("connectivity"),
            records.iter().map(|r| r.scan.as_str()),
        )
        .unwrap();
        let refs = references(&records);
        let score = |agent| {
            let subs = run_baseline(agent, &refs, &graphs).unwrap();
            evaluate(&refs, &graphs, &subs, Coverage::All).unwrap()
        };

        let shortest = score(Baseline::Shortest);
        let s = shortest.summary;
        assert_eq!(s.episodes, 2349);
        assert_eq!((s.sr, s.osr, s.ne), (1.0, 1.0, 0.0));
        assert!((s.spl - 1.0).abs() < 1e-12, "{s:?}");
        assert!(shortest.episodes.iter().all(|e| e.score.ne == 0.0));
        // A few R2R val_unseen reference paths are not shortest paths (their goal can be
        // reached in fewer metres), so the shortest agent's nDTW is just below 1 there.
        assert!(s.ndtw > 0.99 && s.ndtw <= 1.0, "{s:?}");

        let stop = score(Baseline::Stop).summary;
        assert_eq!(stop.tl, 0.0);
        assert!(stop.sr < 0.05, "{stop:?}");
        let random = score(Baseline::Random { seed: 0 }).summary;
        assert!(random.sr < 0.1 && random.tl > 0.0, "{random:?}");
        eprintln!("shortest {s:?}\nstop {stop:?}\nrandom {random:?}");
    }
}
