//! Metric points: stored packed per batch ([`super::packs`]), served as series, downsampled.

use std::collections::BTreeMap;

use icod_api::metric::chart_of;

use super::fence::fence;
use super::packs::{series_by_key, StagePoint};
use super::{now_ms, Store, StoreError, StoreResult};
use crate::events::EventBody;

pub use icod_api::lease::Point;

pub use icod_api::views::Series;

impl Store {
    pub async fn stage_exists(&self, id: &str) -> StoreResult<bool> {
        let row: Option<(i64,)> = sqlx::query_as("SELECT 1 FROM stages WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.is_some())
    }

    /// Stores a batch if the lease is current: all points or none. A point this lease already
    /// stored (same key and iteration: a resent batch) is not stored again; returns how many
    /// were new.
    pub async fn insert_metrics(
        &self,
        lease_id: &str,
        worker_id: &str,
        points: &[Point],
    ) -> StoreResult<usize> {
        let mut tx = self.write_lease_records().await?;
        let now = now_ms();
        let lease = fence(&mut tx, lease_id, worker_id, now).await?;
        let stored = lease.record_points(&mut tx, points, now).await?;
        let events =
            points
                .iter()
                .map(|p| p.iteration)
                .max()
                .map(|iteration| EventBody::Progress {
                    chain_id: lease.chain_id().to_string(),
                    stage_id: lease.stage_id().to_string(),
                    lease_id: lease_id.to_string(),
                    iteration,
                    points: stored,
                });
        self.commit(tx, events.into_iter().collect()).await?;
        Ok(stored)
    }

    /// The stage's series for `keys` (all keys when empty), each downsampled to at most
    /// `max_points` points: its one surviving history, or with `lease` that lease's own points,
    /// including those a later attempt discarded.
    pub async fn stage_metrics(
        &self,
        stage_id: &str,
        keys: &[String],
        max_points: usize,
        lease: Option<&str>,
    ) -> StoreResult<BTreeMap<String, Series>> {
        if !self.stage_exists(stage_id).await? {
            return Err(StoreError::not_found("stage", stage_id));
        }
        if let Some(lease) = lease {
            let found: Option<(i64,)> =
                sqlx::query_as("SELECT 1 FROM leases WHERE id = $1 AND stage_id = $2")
                    .bind(lease)
                    .bind(stage_id)
                    .fetch_optional(&self.pool)
                    .await?;
            if found.is_none() {
                return Err(StoreError::not_found("lease of this stage", lease));
            }
        }
        let mut points = self.stage_points(stage_id, keys, lease).await?;
        if let Some(lease) = lease {
            // A lease's own view includes the points a later attempt discarded.
            let discarded: Vec<(i64, String, i64, f64)> = sqlx::query_as(
                "SELECT attempt, key, iteration, value FROM discarded_metrics
                 WHERE stage_id = $1 AND lease_id = $2",
            )
            .bind(stage_id)
            .bind(lease)
            .fetch_all(&self.pool)
            .await?;
            points.extend(
                discarded
                    .into_iter()
                    .filter(|(_, key, _, _)| keys.is_empty() || keys.contains(key))
                    .map(|(attempt, key, iteration, value)| StagePoint {
                        attempt,
                        key,
                        iteration,
                        value,
                    }),
            );
        }
        let mut by_key = series_by_key(points);
        for key in keys {
            by_key.entry(key.clone()).or_default();
        }
        Ok(by_key
            .into_iter()
            .map(|(key, rows)| {
                let picked = downsample(rows.len(), max_points);
                let series = Series {
                    iterations: picked.iter().map(|&i| rows[i].0).collect(),
                    values: picked.iter().map(|&i| rows[i].1).collect(),
                    total: rows.len(),
                    chart: chart_of(&key),
                };
                (key, series)
            })
            .collect())
    }
}

/// Indices of at most `max` points out of `len`, evenly spread, always the first and the last.
/// `max` below 2 is treated as 2 (a series of one point keeps it).
pub fn downsample(len: usize, max: usize) -> Vec<usize> {
    let max = max.max(2);
    if len <= max {
        return (0..len).collect();
    }
    let mut picked: Vec<usize> = (0..max)
        .map(|i| {
            ((i as u128 * (len as u128 - 1) + (max as u128 - 1) / 2) / (max as u128 - 1)) as usize
        })
        .collect();
    picked.dedup();
    picked
}

#[cfg(test)]
mod tests {
    use super::downsample;

    #[test]
    fn downsampling_keeps_first_and_last_and_respects_the_bound() {
        for len in [0usize, 1, 2, 3, 10, 11, 999, 1000, 12345] {
            for max in [2usize, 3, 7, 100, 1000] {
                let p = downsample(len, max);
                assert!(p.len() <= max.max(2), "len {len} max {max}: {}", p.len());
                assert!(p.windows(2).all(|w| w[0] < w[1]), "strictly increasing");
                if len > 0 {
                    assert_eq!(p[0], 0);
                    assert_eq!(*p.last().unwrap(), len - 1);
                }
                if len <= max {
                    assert_eq!(p.len(), len);
                }
            }
        }
        assert_eq!(downsample(5, 3), vec![0, 2, 4]);
    }
}
