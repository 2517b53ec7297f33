//! The lease fence: whether a lease is current and held by the worker reporting on it, which
//! every worker report checks before it records anything (see the module docs of `store`).
//!
//! [`standing`] and [`fence`] are the only constructors of [`CurrentLease`], and its methods are
//! the only statements that record on, extend, complete or fail a lease: a verb cannot write for
//! a lease it has not fenced inside the same transaction. It builds on nothing else of the store
//! but [`super::packs`], how points are stored: the lease verbs, checkpoints, metrics and
//! evaluations build on it.

use icod_api::checkpoint::CheckpointKind;
use icod_api::lease::{Checkpoint, Point};
use icod_api::status::{ChainStatus, LeaseStatus, StageStatus};
use sqlx::AnyConnection;

use super::packs::insert_points;
use super::{new_id, Engine, StoreError, StoreResult};

/// A lease found current under the write lock: the stage it runs, which attempt, and the verbs
/// that may write for it.
#[derive(Debug)]
pub(crate) struct CurrentLease {
    lease_id: String,
    stage_id: String,
    chain_id: String,
    attempt: i64,
    teacher: String,
    student: Option<String>,
}

/// A stage's lease whose stage or chain was canceled: the worker is to stop, and ending the lease
/// is all that may be written for it.
#[derive(Debug)]
pub(crate) struct CanceledLease {
    lease_id: String,
}

/// Where a lease stands, for a verb of the worker holding it.
#[derive(Debug)]
pub(crate) enum Standing {
    /// Current: the worker may record, complete or fail it.
    Current(CurrentLease),
    /// Still the stage's lease, but the stage or its chain was canceled.
    Canceled(CanceledLease),
}

/// Where `lease_id` stands for `worker_id`; see the module docs of `store`. 404 for a lease
/// that never existed, 403 for another worker's, 409 for one that is not current (expired,
/// ended, replaced, or its stage no longer running for another reason than a cancel).
pub(crate) async fn standing(
    conn: &mut AnyConnection,
    lease_id: &str,
    worker_id: &str,
    now: i64,
) -> StoreResult<Standing> {
    let row = sqlx::query_as::<_, LeaseState>(&format!(
        "SELECT l.status, l.expires_at, l.stage_id, l.attempt, l.worker_id, s.chain_id,
                s.status AS stage_status, c.status AS chain_status, s.teacher, s.student,
                s.current_lease
         FROM leases l JOIN stages s ON s.id = l.stage_id JOIN chains c ON c.id = s.chain_id
         WHERE l.id = $1{}",
        Engine::of(conn).fence_locks()
    ))
    .bind(lease_id)
    .fetch_optional(&mut *conn)
    .await?;
    let row = row.ok_or_else(|| StoreError::not_found("lease", lease_id))?;
    if row.worker_id != worker_id {
        return Err(StoreError::NotHolder {
            lease: lease_id.to_string(),
        });
    }
    let stale = || StoreError::StaleLease(lease_id.to_string());
    if row.status != LeaseStatus::Active
        || row.expires_at <= now
        || row.current_lease.as_deref() != Some(lease_id)
    {
        return Err(stale());
    }
    if row.stage_status == StageStatus::Canceled || row.chain_status == ChainStatus::Canceled {
        return Ok(Standing::Canceled(CanceledLease {
            lease_id: lease_id.to_string(),
        }));
    }
    if row.stage_status != StageStatus::Running {
        return Err(stale());
    }
    Ok(Standing::Current(CurrentLease {
        lease_id: lease_id.to_string(),
        stage_id: row.stage_id,
        chain_id: row.chain_id,
        attempt: row.attempt,
        teacher: row.teacher,
        student: row.student,
    }))
}

/// Checks that `lease_id` is current and held by `worker_id` (see [`standing`]); a canceled
/// stage's lease is not current.
pub(crate) async fn fence(
    conn: &mut AnyConnection,
    lease_id: &str,
    worker_id: &str,
    now: i64,
) -> StoreResult<CurrentLease> {
    match standing(conn, lease_id, worker_id, now).await? {
        Standing::Current(lease) => Ok(lease),
        Standing::Canceled(_) => Err(StoreError::StaleLease(lease_id.to_string())),
    }
}

/// What [`CurrentLease::fail`] left for the retry policy to decide on.
#[derive(Debug, sqlx::FromRow)]
pub(crate) struct Failure {
    /// Attempts used up, this one included.
    pub failures: i64,
    pub max_attempts: i64,
    /// The chain's own `[retry] backoff_seconds`, in ms, when it set one.
    pub backoff_ms: Option<i64>,
}

impl CurrentLease {
    pub fn stage_id(&self) -> &str {
        &self.stage_id
    }

    pub fn chain_id(&self) -> &str {
        &self.chain_id
    }

    pub fn lease_id(&self) -> &str {
        &self.lease_id
    }

    pub fn attempt(&self) -> i64 {
        self.attempt
    }

    /// Refuses a model the stage does not train (checkpoints are per model).
    pub fn check_model(&self, model: &str) -> StoreResult<()> {
        if self.teacher == model || self.student.as_deref() == Some(model) {
            return Ok(());
        }
        let trains: Vec<&str> = std::iter::once(self.teacher.as_str())
            .chain(self.student.as_deref())
            .collect();
        Err(StoreError::Invalid {
            field: "model".into(),
            message: format!("the stage trains {}, not {model:?}", trains.join(" and ")),
        })
    }

    /// Stores metric points under this attempt; a point it already stored (same key and
    /// iteration: a resent batch) is not stored again. Returns how many were new.
    pub async fn record_points(
        &self,
        conn: &mut AnyConnection,
        points: &[Point],
        now: i64,
    ) -> StoreResult<usize> {
        let stored = insert_points(conn, &self.lease_id, points).await?;
        // The batch, for the dashboard's progress and rate of the lease (one row a batch, so
        // points pay for no index by time). One that stored nothing new (a resent batch) adds
        // no row.
        if let (true, Some(first), Some(last)) = (
            stored > 0,
            points.iter().map(|p| p.iteration).min(),
            points.iter().map(|p| p.iteration).max(),
        ) {
            sqlx::query(
                "INSERT INTO metric_batches (lease_id, received_at, min_iteration, max_iteration)
                 VALUES ($1, $2, $3, $4)",
            )
            .bind(&self.lease_id)
            .bind(now)
            .bind(first)
            .bind(last)
            .execute(&mut *conn)
            .await?;
        }
        Ok(stored)
    }

    /// Writes the row of a checkpoint this attempt produced (its blob is the caller's).
    pub async fn record_checkpoint(
        &self,
        conn: &mut AnyConnection,
        checkpoint: NewRow<'_>,
        now: i64,
    ) -> StoreResult<Checkpoint> {
        self.check_model(checkpoint.model)?;
        let row = Checkpoint {
            id: new_id(),
            stage_id: self.stage_id.clone(),
            lease_id: self.lease_id.clone(),
            attempt: self.attempt,
            kind: checkpoint.kind,
            model: checkpoint.model.to_string(),
            sha256: checkpoint.sha256.to_string(),
            size: checkpoint.size as i64,
            created_at: now,
            iteration: checkpoint.iteration,
        };
        let kind = row.kind.as_str();
        sqlx::query(
            "INSERT INTO checkpoints (id, stage_id, lease_id, attempt, kind, model, sha256, size,
                                      created_at, iteration)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)",
        )
        .bind(&row.id)
        .bind(&row.stage_id)
        .bind(&row.lease_id)
        .bind(row.attempt)
        .bind(kind)
        .bind(&row.model)
        .bind(&row.sha256)
        .bind(row.size)
        .bind(row.created_at)
        .bind(row.iteration)
        .execute(&mut *conn)
        .await?;
        Ok(row)
    }

    /// Moves the lease's expiry to `expires_at` (a heartbeat).
    pub async fn extend(&self, conn: &mut AnyConnection, expires_at: i64) -> StoreResult<()> {
        sqlx::query("UPDATE leases SET expires_at = $2 WHERE id = $1")
            .bind(&self.lease_id)
            .bind(expires_at)
            .execute(&mut *conn)
            .await?;
        Ok(())
    }

    /// Ends the lease as completed: its training is over. The stage stays `running` without a
    /// current lease until its evaluations are in (`evaluations::finish_if_evaluated`).
    pub async fn complete(self, conn: &mut AnyConnection, now: i64) -> StoreResult<()> {
        sqlx::query("UPDATE leases SET status = 'completed', ended_at = $2 WHERE id = $1")
            .bind(&self.lease_id)
            .bind(now)
            .execute(&mut *conn)
            .await?;
        sqlx::query("UPDATE stages SET current_lease = NULL WHERE id = $1")
            .bind(&self.stage_id)
            .execute(&mut *conn)
            .await?;
        Ok(())
    }

    /// Ends the lease as failed with `message` and counts the attempt as used up on its stage,
    /// which is left without a lease for the retry policy to queue again or fail.
    pub async fn fail(
        &self,
        conn: &mut AnyConnection,
        message: &str,
        now: i64,
    ) -> StoreResult<Failure> {
        sqlx::query(
            "UPDATE leases SET status = 'failed', ended_at = $2, reason = $3 WHERE id = $1",
        )
        .bind(&self.lease_id)
        .bind(now)
        .bind(message)
        .execute(&mut *conn)
        .await?;
        Ok(sqlx::query_as::<_, Failure>(
            "UPDATE stages SET failures = failures + 1, current_lease = NULL, last_error = $2
             WHERE id = $1 RETURNING failures, max_attempts, backoff_ms",
        )
        .bind(&self.stage_id)
        .bind(format!("attempt {}: {message}", self.attempt))
        .fetch_one(&mut *conn)
        .await?)
    }
}

impl CanceledLease {
    /// Ends the lease: its worker was told to stop.
    pub async fn end(self, conn: &mut AnyConnection, now: i64) -> StoreResult<()> {
        sqlx::query(
            "UPDATE leases SET status = 'canceled', ended_at = $2, reason = 'chain canceled'
             WHERE id = $1",
        )
        .bind(&self.lease_id)
        .bind(now)
        .execute(&mut *conn)
        .await?;
        Ok(())
    }
}

/// The columns of a checkpoint row that its producer chooses.
#[derive(Debug, Clone, Copy)]
pub(crate) struct NewRow<'a> {
    pub kind: CheckpointKind,
    pub model: &'a str,
    pub sha256: &'a str,
    pub size: u64,
    pub iteration: Option<i64>,
}

#[derive(sqlx::FromRow)]
struct LeaseState {
    status: LeaseStatus,
    expires_at: i64,
    stage_id: String,
    attempt: i64,
    worker_id: String,
    chain_id: String,
    stage_status: StageStatus,
    chain_status: ChainStatus,
    teacher: String,
    student: Option<String>,
    current_lease: Option<String>,
}
