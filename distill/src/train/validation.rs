//! Validation during training, and the one rule every stage picks its best checkpoint by
//! (issue 16: S1 had looked at val_unseen only while S2–S4 fell back to val_seen).

use icod_api::evaluation::selection_split;
use icod_api::spec::SelectionMetric;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::reporter::MetricPoint;
use super::rollout::{rollout, Policy, RolloutOptions, MAX_ACTION_LEN};
use super::shards::parallel_map;
use crate::env::{Dataset, Episode};
use crate::eval::{episode_references, evaluate, Coverage, Summary, TrajectoryRecord};
use crate::model::Agent;

/// The splits a stage validates on, in this order, those the dataset has.
pub const VALIDATION_SPLITS: [&str; 2] = icod_api::metric::SPLITS;

/// One validation: per split the dataset has, its summary.
pub type Validation = Vec<(String, Summary)>;

/// Greedy rollouts over (up to `limit` episodes of) a split, scored with R2R's metrics.
pub fn evaluate_split(
    agent: &Agent,
    dataset: &Dataset,
    split: &str,
    batch_size: usize,
    limit: usize,
    no_instructions: bool,
) -> anyhow::Result<(Summary, Vec<TrajectoryRecord>)> {
    let episodes = dataset.split(split)?;
    let episodes = if limit > 0 && limit < episodes.len() {
        &episodes[..limit]
    } else {
        episodes
    };
    let opts = RolloutOptions {
        policy: Policy::Greedy,
        max_action_len: MAX_ACTION_LEN,
        train: false,
        frozen_followers: false,
        no_instructions,
    };
    // Greedy rollouts without dropout draw no randomness, so batches are independent and run
    // on all cores: the metrics are the same whatever the number of threads.
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunks: Vec<&[Episode]> = episodes.chunks(batch_size.max(1)).collect();
    let mut trajectories = Vec::with_capacity(episodes.len());
    for wave in chunks.chunks(threads) {
        for result in parallel_map(wave, |_, chunk| {
            let batch: Vec<&Episode> = chunk.iter().collect();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            rollout(&[agent], 0, dataset, &batch, opts, &mut rng, |_| Ok(()))
        }) {
            trajectories.extend(result?);
        }
    }
    let refs = episode_references(episodes);
    let eval = evaluate(&refs, dataset.graphs(), &trajectories, Coverage::All)?;
    Ok((eval.summary, trajectories))
}

/// Validation metrics of `model` (`None` for S1's one model) on `split` as points, keyed
/// `MetricKey::validation`: `[{model}/]{split}/{metric}` (`Scores::points` of
/// `icod_api::evaluation`, as the server stores an evaluation's).
pub fn summary_points(
    model: Option<&str>,
    split: &str,
    s: &Summary,
    iteration: usize,
) -> Vec<MetricPoint> {
    let pairs = s
        .scores()
        .points(model, split)
        .expect("a stage validates on R2R's splits only (VALIDATION_SPLITS)");
    MetricPoint::at(iteration, pairs)
}

/// The splits a candidate is to be scored on when validation runs elsewhere: those of
/// [`VALIDATION_SPLITS`] the dataset has, as [`validate_splits`] would have validated.
pub fn candidate_splits(dataset: &Dataset) -> Vec<String> {
    VALIDATION_SPLITS
        .iter()
        .filter(|s| dataset.split(s).is_ok())
        .map(|s| s.to_string())
        .collect()
}

/// Greedy validation of `agent` on each of [`VALIDATION_SPLITS`] the dataset has (up to
/// `limit` episodes each).
pub fn validate_splits(
    agent: &Agent,
    dataset: &Dataset,
    batch_size: usize,
    limit: usize,
) -> anyhow::Result<Validation> {
    let mut out = Vec::new();
    for split in VALIDATION_SPLITS {
        if dataset.split(split).is_err() {
            continue;
        }
        let (s, _) = evaluate_split(agent, dataset, split, batch_size, limit, false)?;
        out.push((split.to_string(), s));
    }
    Ok(out)
}

/// What a stage ranks its checkpoints by: `metric` (SR + SPL for R2R, SR + sDTW for RxR) on
/// the selection split (`icod_api::evaluation::selection_split`: val_unseen, else val_seen);
/// `None` when neither was validated. The same for S1 and S2–S4, and for the server's
/// evaluations.
pub fn selection_score(eval: &[(String, Summary)], metric: SelectionMetric) -> Option<f64> {
    selection_split(eval).map(|s| metric.score(&s.scores()))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A one-episode summary with these SR and SPL, the rest zero.
    pub(crate) fn summary(sr: f64, spl: f64) -> Summary {
        Summary {
            episodes: 1,
            ne: 0.0,
            sr,
            osr: sr,
            spl,
            tl: 0.0,
            ndtw: 0.0,
            sdtw: 0.0,
        }
    }

    #[test]
    fn val_unseen_decides_and_val_seen_only_without_it() {
        let both = vec![
            ("val_seen".to_string(), summary(0.9, 0.8)),
            ("val_unseen".to_string(), summary(0.25, 0.5)),
        ];
        let r2r = SelectionMetric::SrSpl;
        assert_eq!(selection_score(&both, r2r), Some(0.75));
        let seen_only = vec![("val_seen".to_string(), summary(0.5, 0.125))];
        assert_eq!(selection_score(&seen_only, r2r), Some(0.625));
        assert_eq!(selection_score(&[], r2r), None);
        let other = vec![("test".to_string(), summary(1.0, 1.0))];
        assert_eq!(
            selection_score(&other, r2r),
            None,
            "only validation splits count"
        );
    }

    /// RxR's rule reads sDTW where R2R's reads SPL, on the same split.
    #[test]
    fn rxr_selects_by_sr_plus_sdtw() {
        let mut unseen = summary(0.25, 0.5);
        unseen.sdtw = 0.125;
        let eval = vec![
            ("val_seen".to_string(), summary(0.9, 0.8)),
            ("val_unseen".to_string(), unseen),
        ];
        assert_eq!(selection_score(&eval, SelectionMetric::SrSdtw), Some(0.375));
        assert_eq!(selection_score(&eval, SelectionMetric::SrSpl), Some(0.75));
    }
}
