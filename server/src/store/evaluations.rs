//! Validation as its own jobs (issue 19; `icod_api::evaluation`). A trainer uploads a candidate
//! checkpoint at each validation point and goes on; here it becomes one evaluation per
//! validation split, which any idle worker leases (before a stage: evaluations finish stages,
//! whose dependents wait), scores and reports. The scores are stored as the stage's validation
//! points at the candidate's iteration, under the training lease that wrote it, so a resumed
//! attempt's discarding of redone work treats them as the trainer's own.
//!
//! A stage whose training lease has completed stays `running`, without a current lease, until
//! its last evaluation is in; then [`finish_if_evaluated`] records each learning model's best
//! checkpoint (`icod_api::evaluation::best_iteration`, the one rule of every stage) and marks
//! the stage succeeded. An evaluation's lease is its row (worker, expiry): a worker that stops
//! heartbeating loses it to the sweeper, which queues it again without counting a failure.

use std::time::Duration;

use icod_api::evaluation::{best_iteration, EvaluationGrant, Scores};
use icod_api::lease::{HeartbeatReply, Point};
use icod_api::placement::WorkerFacts;
use icod_api::spec::{SelectionMetric, StageKind};
use icod_api::stage::StageConfig;
use icod_api::status::{EvaluationStatus, StageStatus};
use icod_api::views::StageEvaluation;
use sha2::{Digest, Sha256};
use sqlx::AnyConnection;

use super::cache::{dataset_fingerprint, settle, Scope, CODE_VERSION};
use super::chain_state::{refresh_chain, Changed, CHANGED};
use super::fence::fence;
use super::leases::fits;
use super::packs::insert_points;
use super::workers::seen_facts;
use super::{ms, new_id, now_ms, Store, StoreError, StoreResult};
use crate::events::EventBody;

/// Failures of one evaluation (the worker reported them) before it is given up: the stage then
/// finishes without that candidate, and says so in its `last_error`.
pub const MAX_EVALUATION_FAILURES: i64 = 3;

/// A candidate checkpoint a training lease uploads, to be scored on `splits`.
#[derive(Debug, Clone)]
pub struct NewCandidate<'a> {
    pub lease_id: &'a str,
    pub worker_id: &'a str,
    pub model: &'a str,
    pub iteration: i64,
    pub splits: &'a [String],
    pub sha256: &'a str,
    pub size: u64,
}

/// Marks the evaluations of earlier attempts of `stage_id` past `from` (all of them when the
/// new attempt `lease_id` starts afresh) discarded: that work is redone, and its candidates
/// with it. Their points, if any, are moved out of the series with the rest (`discard_redone`).
pub(crate) async fn discard_redone_evaluations(
    conn: &mut AnyConnection,
    stage_id: &str,
    lease_id: &str,
    from: Option<i64>,
) -> StoreResult<u64> {
    Ok(sqlx::query(
        "UPDATE evaluations SET status = 'discarded', worker_id = NULL, expires_at = NULL
         WHERE stage_id = $1 AND iteration > $2 AND lease_id != $3
           AND status IN ('queued', 'running', 'done')",
    )
    .bind(stage_id)
    .bind(from.unwrap_or(-1))
    .bind(lease_id)
    .execute(&mut *conn)
    .await?
    .rows_affected())
}

/// What an evaluation's scores are a function of, or `None` when they are never reused (data
/// without a fingerprint, as for the stage cache): the candidate's bytes (its sha256; the
/// model's architecture is in them), the split, the stage's data and the evaluation settings
/// (`eval_episodes`, `eval_batch_size`), and the code version. A candidate with the key of a
/// done evaluation takes its scores instead of being scored again.
pub(crate) fn score_key(
    config: &StageConfig,
    sha256: &str,
    split: &str,
) -> StoreResult<Option<String>> {
    let Some(dataset) = dataset_fingerprint(&config.dataset)? else {
        return Ok(None);
    };
    let settings = &config.settings;
    // A JSON array is an unambiguous encoding of the parts, as for the stage cache's key.
    let canonical = serde_json::json!([
        "icod-scores/1",
        CODE_VERSION,
        sha256,
        split,
        dataset,
        settings.eval_episodes,
        settings.eval_batch_size,
    ]);
    Ok(Some(hex::encode(Sha256::digest(canonical.to_string()))))
}

/// Where an evaluation's scores go: the stage's validation points at the candidate's
/// iteration, under the training lease that wrote the candidate.
struct CandidatePoints<'a> {
    kind: StageKind,
    model: &'a str,
    split: &'a str,
    iteration: i64,
    lease_id: &'a str,
}

impl CandidatePoints<'_> {
    /// Stores `scores` as the validation points; a split that is not a validation split is
    /// refused, naming the field.
    async fn store(&self, conn: &mut AnyConnection, scores: &Scores) -> StoreResult<()> {
        // S1 names its one model's points without the model (`MetricKey`).
        let named = (self.kind != StageKind::S1).then_some(self.model);
        let pairs = scores
            .points(named, self.split)
            .ok_or_else(|| StoreError::Invalid {
                field: "split".into(),
                message: format!("{:?} is not a validation split", self.split),
            })?;
        let points: Vec<Point> = pairs
            .into_iter()
            .map(|(key, value)| Point {
                iteration: self.iteration,
                key,
                value,
            })
            .collect();
        insert_points(conn, self.lease_id, &points).await?;
        Ok(())
    }
}

#[derive(sqlx::FromRow)]
struct Ended {
    kind: StageKind,
    teacher: String,
    student: Option<String>,
    config: String,
    chain_id: String,
}

#[derive(sqlx::FromRow)]
struct Scored {
    model: String,
    iteration: i64,
    split: String,
    sha256: String,
    size: i64,
    scores: Option<String>,
}

/// Finishes `stage_id` if its training has ended (its lease completed) and no evaluation of it
/// is queued or running: per learning model, the best candidate by the stage's `select_by`
/// becomes its `best` checkpoint (a row on the completed lease, the candidate's blob), and the
/// stage succeeds. Pushes the changes onto `events` and settles the chain (dependents may be
/// ready). Returns whether it finished the stage.
pub(crate) async fn finish_if_evaluated(
    conn: &mut AnyConnection,
    stage_id: &str,
    now: i64,
    events: &mut Vec<EventBody>,
) -> StoreResult<bool> {
    let ended = sqlx::query_as::<_, Ended>(
        "SELECT kind, teacher, student, config, chain_id FROM stages
         WHERE id = $1 AND status = 'running' AND current_lease IS NULL",
    )
    .bind(stage_id)
    .fetch_optional(&mut *conn)
    .await?;
    let Some(stage) = ended else {
        return Ok(false);
    };
    let open: Option<(i64,)> = sqlx::query_as(
        "SELECT 1 FROM evaluations WHERE stage_id = $1 AND status IN ('queued', 'running')
         LIMIT 1",
    )
    .bind(stage_id)
    .fetch_optional(&mut *conn)
    .await?;
    if open.is_some() {
        return Ok(false);
    }
    let (lease_id, attempt): (String, i64) = sqlx::query_as(
        "SELECT id, attempt FROM leases WHERE stage_id = $1 AND status = 'completed'
         ORDER BY attempt DESC LIMIT 1",
    )
    .bind(stage_id)
    .fetch_one(&mut *conn)
    .await?;
    let metric = serde_json::from_str::<StageConfig>(&stage.config)
        .map(|c| c.settings.select_by)
        .unwrap_or(SelectionMetric::SrSpl);
    let scored = sqlx::query_as::<_, Scored>(
        "SELECT model, iteration, split, sha256, size, scores FROM evaluations
         WHERE stage_id = $1 AND status = 'done' ORDER BY model, iteration, split",
    )
    .bind(stage_id)
    .fetch_all(&mut *conn)
    .await?;
    for model in stage
        .kind
        .learners(&stage.teacher, stage.student.as_deref())
    {
        // Per iteration its splits' scores (the rows come ordered by model and iteration).
        let mut candidates: Vec<(i64, Vec<(String, Scores)>)> = Vec::new();
        for e in scored.iter().filter(|e| e.model == model) {
            let Some(scores) = e.scores.as_deref() else {
                continue;
            };
            let scores: Scores = serde_json::from_str(scores).map_err(|err| {
                StoreError::Corrupt(format!("evaluation scores of stage {stage_id}: {err}"))
            })?;
            match candidates.last_mut() {
                Some((iteration, splits)) if *iteration == e.iteration => {
                    splits.push((e.split.clone(), scores))
                }
                _ => candidates.push((e.iteration, vec![(e.split.clone(), scores)])),
            }
        }
        let Some(best) = best_iteration(&candidates, metric) else {
            continue;
        };
        let chosen = scored
            .iter()
            .find(|e| e.model == model && e.iteration == best)
            .expect("the best iteration is one of the model's scored candidates");
        let (sha256, size) = (&chosen.sha256, chosen.size);
        sqlx::query(
            "INSERT INTO checkpoints (id, stage_id, lease_id, attempt, kind, model, sha256, size,
                                      created_at, iteration)
             VALUES ($1, $2, $3, $4, 'best', $5, $6, $7, $8, $9)",
        )
        .bind(new_id())
        .bind(stage_id)
        .bind(&lease_id)
        .bind(attempt)
        .bind(model)
        .bind(sha256)
        .bind(size)
        .bind(now)
        .bind(best)
        .execute(&mut *conn)
        .await?;
        tracing::info!(stage = %stage_id, model, iteration = best, "best checkpoint chosen from its evaluations");
    }
    let changed = sqlx::query_as::<_, Changed>(&format!(
        "UPDATE stages SET status = 'succeeded', finished_at = $2 WHERE id = $1 {CHANGED}"
    ))
    .bind(stage_id)
    .bind(now)
    .fetch_one(&mut *conn)
    .await?;
    events.push(changed.into());
    events.extend(refresh_chain(conn, &stage.chain_id).await?);
    let cache_key: Option<String> =
        sqlx::query_scalar("SELECT cache_key FROM stages WHERE id = $1")
            .bind(stage_id)
            .fetch_one(&mut *conn)
            .await?;
    let scope = Scope {
        chains: vec![stage.chain_id.clone()],
        cache_key,
    };
    settle(conn, events, scope).await?;
    Ok(true)
}

/// SQL: evaluation `e` of stage `s` in chain `c` may be leased: queued, its stage running, its
/// chain queued or running.
const GRANTABLE: &str =
    "e.status = 'queued' AND s.status = 'running' AND c.status IN ('queued', 'running')";

/// The first grantable evaluation, in grant order, of a stage with placement requirements
/// that `worker` meets.
async fn first_placed_evaluation(
    conn: &mut AnyConnection,
    worker: &WorkerFacts,
) -> StoreResult<Option<String>> {
    let rows: Vec<(String, String, String)> = sqlx::query_as(&format!(
        "SELECT e.id, s.id, s.requires FROM evaluations e
         JOIN stages s ON s.id = e.stage_id JOIN chains c ON c.id = s.chain_id
         WHERE {GRANTABLE} AND s.requires IS NOT NULL
         ORDER BY e.created_at, e.id"
    ))
    .fetch_all(conn)
    .await?;
    for (evaluation, stage, requires) in rows {
        if fits(&stage, &requires, worker)? {
            return Ok(Some(evaluation));
        }
    }
    Ok(None)
}

/// An evaluation as its worker's verbs find it.
#[derive(sqlx::FromRow)]
struct Held {
    stage_id: String,
    lease_id: String,
    model: String,
    iteration: i64,
    split: String,
    status: EvaluationStatus,
    worker_id: Option<String>,
    expires_at: Option<i64>,
    failures: i64,
    kind: StageKind,
    chain_id: String,
    stage_status: StageStatus,
}

/// The evaluation `id` if `worker_id` holds it now (running, unexpired, its stage running):
/// 404 for none, 403 for another worker's, 409 for one it no longer holds.
async fn held(conn: &mut AnyConnection, id: &str, worker_id: &str, now: i64) -> StoreResult<Held> {
    let row = sqlx::query_as::<_, Held>(
        "SELECT e.stage_id, e.lease_id, e.model, e.iteration, e.split, e.status,
                e.worker_id, e.expires_at, e.failures, s.kind, s.chain_id,
                s.status AS stage_status
         FROM evaluations e JOIN stages s ON s.id = e.stage_id WHERE e.id = $1",
    )
    .bind(id)
    .fetch_optional(&mut *conn)
    .await?
    .ok_or_else(|| StoreError::not_found("evaluation", id))?;
    if row.worker_id.as_deref().is_some_and(|w| w != worker_id) {
        return Err(StoreError::NotHolder {
            lease: id.to_string(),
        });
    }
    if row.status != EvaluationStatus::Running
        || row.worker_id.as_deref() != Some(worker_id)
        || row.expires_at.is_none_or(|e| e <= now)
        || row.stage_status != StageStatus::Running
    {
        return Err(StoreError::StaleLease(id.to_string()));
    }
    Ok(row)
}

fn evaluation_event(
    chain_id: &str,
    stage_id: &str,
    id: &str,
    status: EvaluationStatus,
) -> EventBody {
    EventBody::Evaluation {
        chain_id: chain_id.to_string(),
        stage_id: stage_id.to_string(),
        evaluation_id: id.to_string(),
        status,
    }
}

#[derive(sqlx::FromRow)]
struct Claimed {
    id: String,
    stage_id: String,
    model: String,
    iteration: i64,
    split: String,
    sha256: String,
    size: i64,
}

impl Store {
    /// Records a candidate checkpoint of a current lease (its blob is published by `publish`
    /// first, as for any checkpoint) and queues its evaluations, one per split; a resent
    /// upload queues nothing twice. Returns the evaluations' ids.
    pub async fn record_candidate(
        &self,
        new: NewCandidate<'_>,
        publish: impl std::future::Future<Output = std::io::Result<()>>,
    ) -> Result<Vec<String>, super::checkpoints::RecordError> {
        use super::checkpoints::RecordError;
        publish.await.map_err(RecordError::Publish)?;
        let now = now_ms();
        let mut tx = self.write().await?;
        let lease = fence(&mut tx, new.lease_id, new.worker_id, now).await?;
        lease.check_model(new.model)?;
        let (kind, config): (StageKind, String) =
            sqlx::query_as("SELECT kind, config FROM stages WHERE id = $1")
                .bind(lease.stage_id())
                .fetch_one(&mut *tx)
                .await
                .map_err(StoreError::from)?;
        let config: StageConfig = serde_json::from_str(&config)
            .map_err(|e| StoreError::Corrupt(format!("stage {} config: {e}", lease.stage_id())))?;
        let mut ids = Vec::with_capacity(new.splits.len());
        let mut events = Vec::new();
        for split in new.splits {
            let id = new_id();
            // N.B. a blob already scored on this split with the same data and settings takes
            // those scores: S2 and S4 score their frozen teacher at iteration 0, an earlier
            // stage's best, and scoring a large model on R2R's val_unseen takes minutes.
            let key = score_key(&config, new.sha256, split)?;
            let earlier: Option<(String, String)> = match &key {
                Some(key) => sqlx::query_as(
                    "SELECT id, scores FROM evaluations WHERE score_key = $1 AND status = 'done'
                     ORDER BY finished_at, id LIMIT 1",
                )
                .bind(key)
                .fetch_optional(&mut *tx)
                .await
                .map_err(StoreError::from)?,
                None => None,
            };
            let (status, done_at) = match earlier {
                Some(_) => (EvaluationStatus::Done, Some(now)),
                None => (EvaluationStatus::Queued, None),
            };
            let inserted = sqlx::query(
                "INSERT INTO evaluations (id, stage_id, lease_id, attempt, model, iteration, split,
                                          sha256, size, status, created_at, started_at,
                                          finished_at, scores, score_key, reused_from)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $12, $13, $14, $15)
                 ON CONFLICT (lease_id, model, iteration, split) DO NOTHING",
            )
            .bind(&id)
            .bind(lease.stage_id())
            .bind(lease.lease_id())
            .bind(lease.attempt())
            .bind(new.model)
            .bind(new.iteration)
            .bind(split)
            .bind(new.sha256)
            .bind(new.size as i64)
            .bind(status)
            .bind(now)
            .bind(done_at)
            .bind(earlier.as_ref().map(|(_, scores)| scores))
            .bind(&key)
            .bind(earlier.as_ref().map(|(from, _)| from))
            .execute(&mut *tx)
            .await
            .map_err(StoreError::from)?
            .rows_affected();
            if inserted == 0 {
                continue;
            }
            if let Some((from, scores)) = &earlier {
                let scores: Scores = serde_json::from_str(scores)
                    .map_err(|e| StoreError::Corrupt(format!("evaluation {from}'s scores: {e}")))?;
                CandidatePoints {
                    kind,
                    model: new.model,
                    split,
                    iteration: new.iteration,
                    lease_id: lease.lease_id(),
                }
                .store(&mut tx, &scores)
                .await?;
                tracing::info!(stage = %lease.stage_id(), model = new.model,
                               iteration = new.iteration, split = %split, from = %from,
                               "candidate already scored: its scores are reused");
            }
            events.push(evaluation_event(
                lease.chain_id(),
                lease.stage_id(),
                &id,
                status,
            ));
            ids.push(id);
        }
        self.commit(tx, events).await?;
        Ok(ids)
    }

    /// Leases the oldest queued evaluation of a running stage of a queued or running chain to
    /// `worker_id`, if there is one. An evaluation goes only where its stage could run: a
    /// stage's `[placement]` requirements apply to scoring its candidates too (a model that
    /// needs a big machine to train needs one to load), and the one such evaluation this
    /// worker may take, if any, competes in the same order.
    pub async fn grant_evaluation(
        &self,
        worker_id: &str,
        lease_duration: Duration,
    ) -> StoreResult<Option<EvaluationGrant>> {
        // N.B. a look without the write lock first: most polls find nothing.
        let any: Option<(i64,)> =
            sqlx::query_as("SELECT 1 FROM evaluations WHERE status = 'queued' LIMIT 1")
                .fetch_optional(&self.pool)
                .await?;
        if any.is_none() {
            return Ok(None);
        }
        let now = now_ms();
        let expires_at = now + ms(lease_duration);
        let mut tx = self.write().await?;
        // N.B. a worker never registered (impossible behind the API) has no facts: it meets
        // only evaluations of stages without requirements.
        let facts = seen_facts(&mut tx, worker_id, now)
            .await?
            .unwrap_or_default();
        let placed = first_placed_evaluation(&mut tx, &facts).await?;
        let claimed = sqlx::query_as::<_, Claimed>(&format!(
            "UPDATE evaluations
                 SET status = 'running', worker_id = $1, expires_at = $2,
                     started_at = COALESCE(started_at, $3)
                 WHERE status = 'queued' AND id = (
                     SELECT e.id FROM evaluations e
                     JOIN stages s ON s.id = e.stage_id JOIN chains c ON c.id = s.chain_id
                     WHERE {GRANTABLE} AND (s.requires IS NULL OR e.id = $4)
                     ORDER BY e.created_at, e.id LIMIT 1{})
                 RETURNING id, stage_id, model, iteration, split, sha256, size",
            self.engine.skip_locked("e")
        ))
        .bind(worker_id)
        .bind(expires_at)
        .bind(now)
        .bind(placed)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(c) = claimed else {
            return Ok(None);
        };
        let (chain_id, stage, config): (String, String, String) =
            sqlx::query_as("SELECT chain_id, name, config FROM stages WHERE id = $1")
                .bind(&c.stage_id)
                .fetch_one(&mut *tx)
                .await?;
        let events = vec![evaluation_event(
            &chain_id,
            &c.stage_id,
            &c.id,
            EvaluationStatus::Running,
        )];
        self.commit(tx, events).await?;
        let config = serde_json::from_str(&config)
            .map_err(|e| StoreError::Corrupt(format!("stage {} config: {e}", c.stage_id)))?;
        Ok(Some(EvaluationGrant {
            blob: format!("/api/v1/evaluations/{}/checkpoint", c.id),
            id: c.id,
            stage_id: c.stage_id,
            chain_id,
            stage,
            model: c.model,
            iteration: c.iteration,
            split: c.split,
            sha256: c.sha256,
            size: c.size,
            config,
            expires_at,
            heartbeat_ms: ms(lease_duration / 3),
        }))
    }

    /// Extends an evaluation its worker holds; answers `cancel` when its stage or chain was
    /// canceled (the evaluation is then given back), 409 when the worker no longer holds it.
    pub async fn evaluation_heartbeat(
        &self,
        id: &str,
        worker_id: &str,
        lease_duration: Duration,
    ) -> StoreResult<HeartbeatReply> {
        let now = now_ms();
        let mut tx = self.write().await?;
        super::workers::mark_seen(&mut tx, worker_id, now).await?;
        let canceled: Option<(i64,)> = sqlx::query_as(
            "SELECT 1 FROM evaluations e JOIN stages s ON s.id = e.stage_id
             JOIN chains c ON c.id = s.chain_id
             WHERE e.id = $1 AND e.worker_id = $2 AND e.status = 'running'
               AND (s.status = 'canceled' OR c.status = 'canceled')",
        )
        .bind(id)
        .bind(worker_id)
        .fetch_optional(&mut *tx)
        .await?;
        if canceled.is_some() {
            sqlx::query(
                "UPDATE evaluations SET status = 'queued', worker_id = NULL, expires_at = NULL
                 WHERE id = $1",
            )
            .bind(id)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            return Ok(HeartbeatReply {
                cancel: true,
                expires_at: None,
            });
        }
        held(&mut tx, id, worker_id, now).await?;
        let expires_at = now + ms(lease_duration);
        sqlx::query("UPDATE evaluations SET expires_at = $2 WHERE id = $1")
            .bind(id)
            .bind(expires_at)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(HeartbeatReply {
            cancel: false,
            expires_at: Some(expires_at),
        })
    }

    /// Stores an evaluation's scores as its stage's validation points at the candidate's
    /// iteration and finishes the stage if that was the last it waited for. Reporting the same
    /// scores again after they were stored answers the same.
    pub async fn record_evaluation(
        &self,
        id: &str,
        worker_id: &str,
        scores: &Scores,
    ) -> StoreResult<StageEvaluation> {
        let now = now_ms();
        let mut tx = self.write().await?;
        let done: Option<(String,)> = sqlx::query_as(
            "SELECT id FROM evaluations WHERE id = $1 AND worker_id = $2 AND status = 'done'",
        )
        .bind(id)
        .bind(worker_id)
        .fetch_optional(&mut *tx)
        .await?;
        if done.is_some() {
            drop(tx);
            return self.evaluation(id).await;
        }
        let e = held(&mut tx, id, worker_id, now).await?;
        CandidatePoints {
            kind: e.kind,
            model: &e.model,
            split: &e.split,
            iteration: e.iteration,
            lease_id: &e.lease_id,
        }
        .store(&mut tx, scores)
        .await?;
        let scores_json = serde_json::to_string(scores).expect("scores serialize");
        sqlx::query(
            "UPDATE evaluations SET status = 'done', finished_at = $2, scores = $3,
                                    expires_at = NULL
             WHERE id = $1",
        )
        .bind(id)
        .bind(now)
        .bind(&scores_json)
        .execute(&mut *tx)
        .await?;
        let mut events = vec![evaluation_event(
            &e.chain_id,
            &e.stage_id,
            id,
            EvaluationStatus::Done,
        )];
        finish_if_evaluated(&mut tx, &e.stage_id, now, &mut events).await?;
        self.commit(tx, events).await?;
        self.evaluation(id).await
    }

    /// Records a failure the worker reported: the evaluation is queued again, or after
    /// [`MAX_EVALUATION_FAILURES`] given up (its stage then finishes without it and says so).
    pub async fn fail_evaluation(
        &self,
        id: &str,
        worker_id: &str,
        message: &str,
    ) -> StoreResult<StageEvaluation> {
        let now = now_ms();
        let mut tx = self.write().await?;
        let e = held(&mut tx, id, worker_id, now).await?;
        let failures = e.failures + 1;
        let give_up = failures >= MAX_EVALUATION_FAILURES;
        let status = if give_up {
            EvaluationStatus::Failed
        } else {
            EvaluationStatus::Queued
        };
        sqlx::query(
            "UPDATE evaluations SET status = $2, failures = $3, last_error = $4,
                                    expires_at = NULL, finished_at = $5,
                                    worker_id = CASE WHEN $6 = 1 THEN worker_id END
             WHERE id = $1",
        )
        .bind(id)
        .bind(status)
        .bind(failures)
        .bind(message)
        .bind(give_up.then_some(now))
        .bind(give_up as i64)
        .execute(&mut *tx)
        .await?;
        let mut events = vec![evaluation_event(&e.chain_id, &e.stage_id, id, status)];
        if give_up {
            sqlx::query("UPDATE stages SET last_error = $2 WHERE id = $1")
                .bind(&e.stage_id)
                .bind(format!(
                    "the evaluation of {} at iteration {} on {} failed {failures} times and was \
                     given up (the best is chosen without it): {message}",
                    e.model, e.iteration, e.split
                ))
                .execute(&mut *tx)
                .await?;
            finish_if_evaluated(&mut tx, &e.stage_id, now, &mut events).await?;
        }
        self.commit(tx, events).await?;
        self.evaluation(id).await
    }

    /// Queues again every evaluation whose worker stopped heartbeating (no failure counted: a
    /// lost worker is not the evaluation's fault). Returns how many.
    pub async fn expire_evaluations(&self) -> StoreResult<u64> {
        let now = now_ms();
        let any: Option<(i64,)> = sqlx::query_as(
            "SELECT 1 FROM evaluations WHERE status = 'running' AND expires_at <= $1 LIMIT 1",
        )
        .bind(now)
        .fetch_optional(&self.pool)
        .await?;
        if any.is_none() {
            return Ok(0);
        }
        let mut tx = self.write().await?;
        let expired: Vec<(String, String)> = sqlx::query_as(
            "UPDATE evaluations SET status = 'queued', worker_id = NULL, expires_at = NULL,
                                    last_error = 'no heartbeat before expiry (worker lost)'
             WHERE status = 'running' AND expires_at <= $1 RETURNING id, stage_id",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let mut events = Vec::with_capacity(expired.len());
        for (id, stage_id) in &expired {
            let (chain_id,): (String,) =
                sqlx::query_as("SELECT chain_id FROM stages WHERE id = $1")
                    .bind(stage_id)
                    .fetch_one(&mut *tx)
                    .await?;
            events.push(evaluation_event(
                &chain_id,
                stage_id,
                id,
                EvaluationStatus::Queued,
            ));
        }
        self.commit(tx, events).await?;
        if !expired.is_empty() {
            tracing::info!(expired = expired.len(), "evaluations expired; queued again");
        }
        Ok(expired.len() as u64)
    }

    /// One evaluation, as the stage view lists it.
    pub async fn evaluation(&self, id: &str) -> StoreResult<StageEvaluation> {
        let rows = self.evaluations_where("e.id = $1", id).await?;
        rows.into_iter()
            .next()
            .map(|(_, e)| e)
            .ok_or_else(|| StoreError::not_found("evaluation", id))
    }

    /// The evaluations of a chain's stages, each with its stage's id, in the order they were
    /// queued.
    pub async fn chain_evaluations(
        &self,
        chain_id: &str,
    ) -> StoreResult<Vec<(String, StageEvaluation)>> {
        self.evaluations_where(
            "e.stage_id IN (SELECT id FROM stages WHERE chain_id = $1)",
            chain_id,
        )
        .await
    }

    async fn evaluations_where(
        &self,
        filter: &str,
        value: &str,
    ) -> StoreResult<Vec<(String, StageEvaluation)>> {
        #[derive(sqlx::FromRow)]
        struct Row {
            id: String,
            stage_id: String,
            model: String,
            iteration: i64,
            split: String,
            sha256: String,
            status: EvaluationStatus,
            worker_id: Option<String>,
            worker: Option<String>,
            attempt: i64,
            last_error: Option<String>,
            scores: Option<String>,
            reused_from: Option<String>,
        }
        let rows = sqlx::query_as::<_, Row>(&format!(
            "SELECT e.id, e.stage_id, e.model, e.iteration, e.split, e.sha256, e.status, e.worker_id,
                    w.name AS worker,
                    e.attempt, e.last_error, e.scores, e.reused_from
             FROM evaluations e LEFT JOIN workers w ON w.id = e.worker_id
             WHERE {filter} ORDER BY e.created_at, e.id"
        ))
        .bind(value)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows
            .into_iter()
            .map(|r| {
                let scores = r
                    .scores
                    .as_deref()
                    .and_then(|s| serde_json::from_str::<Scores>(s).ok());
                let evaluation = StageEvaluation {
                    id: r.id,
                    model: r.model,
                    iteration: r.iteration,
                    split: r.split,
                    sha256: r.sha256,
                    status: r.status,
                    worker_id: r.worker_id,
                    worker: r.worker,
                    attempt: r.attempt,
                    sr: scores.map(|s| s.sr),
                    spl: scores.map(|s| s.spl),
                    last_error: r.last_error,
                    reused_from: r.reused_from,
                    waiting: None,
                };
                (r.stage_id, evaluation)
            })
            .collect())
    }

    /// The candidate checkpoint an evaluation scores: its sha256 and size, for its download.
    pub async fn evaluation_candidate(&self, id: &str) -> StoreResult<(String, i64)> {
        sqlx::query_as("SELECT sha256, size FROM evaluations WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::not_found("evaluation", id))
    }
}
