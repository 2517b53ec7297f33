//! Validation as its own jobs (issue 19): at a validation point a trainer uploads the model as a
//! *candidate* and goes on training; the server queues one evaluation (candidate × split) per
//! validation split, which any idle worker leases; the scores come back as the stage's
//! validation points at that iteration, and the stage picks its best checkpoint once all of
//! them are in. This module is the part both sides share: the scores, the one rule a best is
//! chosen by, and the evaluation grant.

use serde::{Deserialize, Serialize};

use crate::metric::{MetricKey, SPLITS};
use crate::spec::SelectionMetric;

/// R2R's metrics of one model on one split (the paper's Sec. 5.1): what an evaluation reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Scores {
    /// Episodes scored (at least one).
    #[cfg_attr(feature = "openapi", schema(minimum = 1))]
    pub episodes: i64,
    pub sr: f64,
    pub spl: f64,
    pub ne: f64,
    pub osr: f64,
    pub tl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
}

impl Scores {
    /// The metrics by their names in metric keys (`VALIDATION_METRICS`).
    fn metrics(&self) -> [(&'static str, f64); 7] {
        [
            ("sr", self.sr),
            ("spl", self.spl),
            ("ne", self.ne),
            ("osr", self.osr),
            ("tl", self.tl),
            ("ndtw", self.ndtw),
            ("sdtw", self.sdtw),
        ]
    }

    /// The validation points of `model` (`None` for S1's one model) on `split`, keyed
    /// [`MetricKey::validation`]; `None` when `split` is not one of [`SPLITS`].
    pub fn points(&self, model: Option<&str>, split: &str) -> Option<Vec<(String, f64)>> {
        self.metrics()
            .into_iter()
            .map(|(metric, value)| {
                MetricKey::validation(model, split, metric).map(|k| (k.to_string(), value))
            })
            .collect()
    }

    /// The name of the first field that is not a finite number, if any.
    pub fn not_finite(&self) -> Option<&'static str> {
        self.metrics()
            .into_iter()
            .find(|(_, v)| !v.is_finite())
            .map(|(name, _)| name)
    }
}

impl SelectionMetric {
    /// This rule's score of one split's results.
    pub fn score(self, s: &Scores) -> f64 {
        match self {
            SelectionMetric::SrSpl => s.sr + s.spl,
            SelectionMetric::SrSdtw => s.sr + s.sdtw,
        }
    }
}

/// The split a stage ranks its checkpoints on: val_unseen, the split results are reported on
/// (the paper's Sec. 5), or val_seen when there is no val_unseen; `None` when neither is in
/// `eval`. The one rule of every stage, whoever validates (the trainer itself or the server's
/// evaluations).
pub fn selection_split<T>(eval: &[(String, T)]) -> Option<&T> {
    let pick = |name: &str| eval.iter().find(|(s, _)| s == name).map(|(_, t)| t);
    pick(SPLITS[1]).or_else(|| pick(SPLITS[0]))
}

/// Of `candidates` (iteration, per split its scores), in any order, the iteration to keep as
/// the best: the highest score by `metric` on [`selection_split`], the earliest of equal
/// scores (a tie keeps the checkpoint that got there first, as a trainer validating in order
/// does); `None` when no candidate has a selection split.
pub fn best_iteration(
    candidates: &[(i64, Vec<(String, Scores)>)],
    metric: SelectionMetric,
) -> Option<i64> {
    let mut best: Option<(f64, i64)> = None;
    for (iteration, eval) in candidates {
        let Some(s) = selection_split(eval) else {
            continue;
        };
        let score = metric.score(s);
        let better = match best {
            None => true,
            Some((b, at)) => score > b || (score == b && *iteration < at),
        };
        if better {
            best = Some((score, *iteration));
        }
    }
    best.map(|(_, at)| at)
}

/// An evaluation leased to a worker: score `model` as it was at `iteration` of the stage, on
/// `split`, with the stage's dataset and evaluation settings (`config`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EvaluationGrant {
    /// The evaluation's id; its verbs are under `/api/v1/evaluations/{id}/…`.
    pub id: String,
    pub stage_id: String,
    pub chain_id: String,
    /// The plan's id of the stage, e.g. `s2:L>B`.
    pub stage: String,
    pub model: String,
    pub iteration: i64,
    pub split: String,
    /// The candidate checkpoint's sha256 and size; its bytes are at `blob`.
    pub sha256: String,
    pub size: i64,
    pub blob: String,
    /// The stage's config (`StageConfig`): its dataset and `eval_batch_size`/`eval_episodes`.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub config: serde_json::Value,
    pub expires_at: i64,
    pub heartbeat_ms: i64,
}

/// What a lease poll hands a worker that can evaluate: a stage to train, or an evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum Assignment {
    /// An evaluation, under its own key (a stage grant has no `evaluation` field).
    Evaluation { evaluation: EvaluationGrant },
    /// A stage, as a worker that does not evaluate gets it.
    Stage(crate::lease::Grant),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scores(sr: f64, spl: f64) -> Scores {
        Scores {
            episodes: 1,
            sr,
            spl,
            ne: 0.0,
            osr: sr,
            tl: 0.0,
            ndtw: 0.0,
            sdtw: spl / 2.0,
        }
    }

    #[test]
    fn the_best_is_the_highest_val_unseen_score_and_the_earliest_of_a_tie() {
        let at = |it: i64, seen: f64, unseen: f64| {
            (
                it,
                vec![
                    ("val_seen".to_string(), scores(seen, seen)),
                    ("val_unseen".to_string(), scores(unseen, unseen)),
                ],
            )
        };
        // Out of order, as evaluations finish: 20 and 40 tie on val_unseen (1.0), 30 is best
        // on val_seen only, which does not count.
        let candidates = vec![
            at(40, 0.1, 0.5),
            at(30, 0.9, 0.25),
            at(20, 0.2, 0.5),
            at(0, 0.0, 0.0),
        ];
        assert_eq!(
            best_iteration(&candidates, SelectionMetric::SrSpl),
            Some(20)
        );
        // Without val_unseen anywhere, val_seen decides.
        let seen_only: Vec<_> = candidates
            .iter()
            .map(|(it, e)| (*it, e[..1].to_vec()))
            .collect();
        assert_eq!(best_iteration(&seen_only, SelectionMetric::SrSpl), Some(30));
        assert_eq!(best_iteration(&[], SelectionMetric::SrSpl), None);
        // RxR's rule reads sDTW (here spl / 2): 0.5 + 0.25 at 20 and 40, a tie again.
        assert_eq!(
            best_iteration(&candidates, SelectionMetric::SrSdtw),
            Some(20)
        );
    }

    #[test]
    fn points_are_the_validation_keys_of_the_model() {
        let p = scores(0.5, 0.25).points(Some("B"), "val_unseen").unwrap();
        assert_eq!(p[0], ("B/val_unseen/sr".to_string(), 0.5));
        assert_eq!(p[1], ("B/val_unseen/spl".to_string(), 0.25));
        assert_eq!(p.len(), crate::metric::VALIDATION_METRICS.len());
        let s1 = scores(0.5, 0.25).points(None, "val_seen").unwrap();
        assert_eq!(s1[0].0, "val_seen/sr");
        assert!(scores(0.5, 0.25).points(None, "test").is_none());
    }

    #[test]
    fn a_stage_grant_and_an_evaluation_grant_are_told_apart() {
        let e = EvaluationGrant {
            id: "e".into(),
            stage_id: "s".into(),
            chain_id: "c".into(),
            stage: "s1:L".into(),
            model: "L".into(),
            iteration: 20,
            split: "val_unseen".into(),
            sha256: "ab".repeat(32),
            size: 10,
            blob: "/api/v1/evaluations/e/checkpoint".into(),
            config: serde_json::json!({}),
            expires_at: 1,
            heartbeat_ms: 1,
        };
        let json = serde_json::to_value(Assignment::Evaluation { evaluation: e }).unwrap();
        assert_eq!(json["evaluation"]["split"], "val_unseen");
        let back: Assignment = serde_json::from_value(json).unwrap();
        assert!(
            matches!(back, Assignment::Evaluation { evaluation } if evaluation.iteration == 20)
        );
    }
}
