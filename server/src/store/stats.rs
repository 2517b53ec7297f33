//! The numbers `GET /metrics` exposes. Every one is read from the database, not counted in
//! memory, so counters survive restarts and agree with what the API shows.

use super::{Store, StoreResult};

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stats {
    /// Stages waiting to run (`queued`, whether or not their dependencies are done yet).
    pub queued_stages: i64,
    /// Stages ready to be granted now: queued, past their backoff, dependencies succeeded,
    /// chain neither paused nor canceled.
    pub ready_stages: i64,
    pub live_leases: i64,
    /// Leases that ever ended by expiry (a worker lost).
    pub lease_expiries: i64,
    /// Stages that succeeded through a worker: their count and total wall time (first grant to
    /// success, in seconds). Stages completed from the cache are counted apart.
    pub stage_durations_count: i64,
    pub stage_durations_sum_seconds: f64,
    pub cached_stages: i64,
    /// Metric points ever stored: the sum of each lease's count, not a scan of the points.
    pub metric_points: i64,
}

impl Store {
    pub async fn stats(&self) -> StoreResult<Stats> {
        let (queued_stages, ready_stages, live_leases, lease_expiries, metric_points): (
            i64,
            i64,
            i64,
            i64,
            i64,
        ) = sqlx::query_as(
            "SELECT
                    (SELECT COUNT(*) FROM stages WHERE status = 'queued'),
                    (SELECT COUNT(*) FROM stages s JOIN chains c ON c.id = s.chain_id
                     WHERE s.status = 'queued' AND s.not_before <= $1
                       AND c.status IN ('queued', 'running')
                       AND NOT EXISTS (
                           SELECT 1 FROM stage_deps d JOIN stages p ON p.id = d.depends_on
                           WHERE d.stage_id = s.id AND p.status != 'succeeded')),
                    (SELECT COUNT(*) FROM leases WHERE status = 'active'),
                    (SELECT COUNT(*) FROM leases WHERE status = 'expired'),
                    (SELECT CAST(COALESCE(SUM(points_stored), 0) AS BIGINT) FROM leases)",
        )
        .bind(super::now_ms())
        .fetch_one(&self.pool)
        .await?;
        let (stage_durations_count, duration_ms, cached_stages): (i64, i64, i64) = sqlx::query_as(
            "SELECT
                    COUNT(*) FILTER (WHERE cached_from IS NULL),
                    CAST(COALESCE(SUM(finished_at - started_at)
                                  FILTER (WHERE cached_from IS NULL), 0) AS BIGINT),
                    COUNT(*) FILTER (WHERE cached_from IS NOT NULL)
                 FROM stages WHERE status = 'succeeded'",
        )
        .fetch_one(&self.pool)
        .await?;
        Ok(Stats {
            queued_stages,
            ready_stages,
            live_leases,
            lease_expiries,
            stage_durations_count,
            stage_durations_sum_seconds: duration_ms as f64 / 1000.0,
            cached_stages,
            metric_points,
        })
    }
}
