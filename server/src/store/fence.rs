//! The lease fence: whether a lease is current and held by the worker reporting on it, which
//! every worker report checks before it records anything (see the module docs of `store`). A
//! leaf of the store: the lease verbs, checkpoints and metrics all build on it.

use icod_api::spec::StageKind;
use icod_api::status::{ChainStatus, LeaseStatus, StageStatus};
use sqlx::SqliteConnection;

use super::{StoreError, StoreResult};

/// What a current lease is: the stage it runs and which attempt.
#[derive(Debug, Clone)]
pub struct Fenced {
    pub stage_id: String,
    pub chain_id: String,
    pub attempt: i64,
    pub teacher: String,
    pub student: Option<String>,
    /// The models the stage trains ([`StageKind::learners`]).
    pub learners: Vec<String>,
}

/// Where a lease stands, for a verb of the worker holding it.
#[derive(Debug, Clone)]
pub(crate) enum Standing {
    /// Current: the worker may record, complete or fail it.
    Current(Fenced),
    /// Still the stage's lease, but the stage or its chain was canceled: the worker is to stop.
    Canceled,
}

/// Where `lease_id` stands for `worker_id`; see the module docs of `store`. 404 for a lease
/// that never existed, 403 for another worker's, 409 for one that is not current (expired,
/// ended, replaced, or its stage no longer running for another reason than a cancel).
pub(crate) async fn standing(
    conn: &mut SqliteConnection,
    lease_id: &str,
    worker_id: &str,
    now: i64,
) -> StoreResult<Standing> {
    let row = sqlx::query_as::<_, LeaseState>(
        "SELECT l.status, l.expires_at, l.stage_id, l.attempt, l.worker_id, s.chain_id,
                s.status AS stage_status, c.status AS chain_status, s.kind, s.teacher,
                s.student, s.current_lease
         FROM leases l JOIN stages s ON s.id = l.stage_id JOIN chains c ON c.id = s.chain_id
         WHERE l.id = ?1",
    )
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
        return Ok(Standing::Canceled);
    }
    if row.stage_status != StageStatus::Running {
        return Err(stale());
    }
    let learners = row
        .kind
        .learners(&row.teacher, row.student.as_deref())
        .into_iter()
        .map(String::from)
        .collect();
    Ok(Standing::Current(Fenced {
        stage_id: row.stage_id,
        chain_id: row.chain_id,
        attempt: row.attempt,
        teacher: row.teacher,
        student: row.student,
        learners,
    }))
}

/// Checks that `lease_id` is current and held by `worker_id` (see [`standing`]); a canceled
/// stage's lease is not current.
pub(crate) async fn fence(
    conn: &mut SqliteConnection,
    lease_id: &str,
    worker_id: &str,
    now: i64,
) -> StoreResult<Fenced> {
    match standing(conn, lease_id, worker_id, now).await? {
        Standing::Current(fenced) => Ok(fenced),
        Standing::Canceled => Err(StoreError::StaleLease(lease_id.to_string())),
    }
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
    kind: StageKind,
    teacher: String,
    student: Option<String>,
    current_lease: Option<String>,
}
