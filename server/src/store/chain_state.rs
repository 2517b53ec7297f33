//! A chain's status as its stages make it, and the stage changes that announce themselves: a
//! leaf of the store, which the chain verbs, the lease verbs and the stage cache all build on.

use icod_api::status::{ChainStatus, StageStatus};
use sqlx::AnyConnection;

use super::{now_ms, StoreError, StoreResult};
use crate::events::EventBody;

/// Recomputes a chain's status from its stages. `paused` and `canceled` are kept: an operator
/// set them. Returns the event to announce when the status changed.
pub(crate) async fn refresh_chain(
    conn: &mut AnyConnection,
    chain_id: &str,
) -> StoreResult<Option<EventBody>> {
    let before = chain_status(conn, chain_id).await?;
    refresh_chain_from(conn, chain_id, before).await
}

/// [`refresh_chain`] for a caller that read the chain's status `before` in its transaction
/// already, in a statement it needed anyway (the grant's claim): one round trip fewer.
pub(crate) async fn refresh_chain_from(
    conn: &mut AnyConnection,
    chain_id: &str,
    before: ChainStatus,
) -> StoreResult<Option<EventBody>> {
    let (after,): (ChainStatus,) = sqlx::query_as(
        "UPDATE chains SET updated_at = $2, status = CASE
            WHEN status IN ('paused', 'canceled') THEN status
            WHEN EXISTS (SELECT 1 FROM stages WHERE chain_id = $1 AND status = 'failed')
                THEN 'failed'
            WHEN NOT EXISTS (SELECT 1 FROM stages WHERE chain_id = $1 AND status != 'succeeded')
                THEN 'succeeded'
            WHEN EXISTS (SELECT 1 FROM stages
                         WHERE chain_id = $1 AND status IN ('running', 'succeeded'))
                THEN 'running'
            ELSE 'queued' END
         WHERE id = $1 RETURNING status",
    )
    .bind(chain_id)
    .bind(now_ms())
    .fetch_one(conn)
    .await?;
    Ok((after != before).then(|| chain_event(chain_id, after)))
}

pub(crate) fn chain_event(chain_id: &str, status: ChainStatus) -> EventBody {
    EventBody::Chain {
        chain_id: chain_id.to_string(),
        status,
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct Changed {
    id: String,
    pub(crate) chain_id: String,
    name: String,
    status: StageStatus,
    attempt: i64,
}

/// `RETURNING` columns for stage updates that announce themselves.
pub(crate) const CHANGED: &str = "RETURNING id, chain_id, name, status, attempt";

impl From<Changed> for EventBody {
    fn from(c: Changed) -> Self {
        EventBody::Stage {
            chain_id: c.chain_id,
            stage_id: c.id,
            stage: c.name,
            status: c.status,
            attempt: c.attempt,
            cached_from: None,
        }
    }
}

pub(crate) async fn chain_status(conn: &mut AnyConnection, id: &str) -> StoreResult<ChainStatus> {
    let row: Option<(ChainStatus,)> = sqlx::query_as("SELECT status FROM chains WHERE id = $1")
        .bind(id)
        .fetch_optional(conn)
        .await?;
    row.map(|r| r.0)
        .ok_or_else(|| StoreError::not_found("chain", id))
}
