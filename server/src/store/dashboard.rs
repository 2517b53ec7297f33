//! What the dashboard shows beyond the API's records: a page of chains with their progress and
//! best scores, each running stage's progress (iteration, rate, ETA, worker), and the workers
//! with what they run. Every number is read from the database; rates come from the time the
//! server stored each batch of metric points (`metric_batches`, a row a batch).
//!
//! Built for thousands of chains and hundreds of thousands of points: a page reads its chains
//! by the `(status, id)` index, then their stages and scores with one query each, by the
//! stages' and series' indexes.

use std::collections::{BTreeMap, HashMap};

use icod_api::metric::MetricKey;
use icod_api::spec::ChainSpec;
use icod_api::status::StageStatus;
use serde::Serialize;

use super::chains::{ChainDetail, Stage};
use super::packs::unpack;
use super::{now_ms, Store, StoreError, StoreResult};

/// How far back the iteration rate looks.
const RATE_WINDOW_MS: i64 = 60_000;

#[derive(Debug, Clone, Serialize)]
pub struct ChainRow {
    pub id: String,
    pub name: String,
    pub status: String,
    pub created_at: i64,
    pub stages_done: i64,
    pub stages_total: i64,
    /// The first running stage (plan id) and the worker running it.
    pub current_stage: Option<String>,
    pub current_worker: Option<String>,
    /// Per model in chain order: the best val_unseen SR any of its stages reported.
    pub best_sr: Vec<(String, Option<f64>)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ChainListing {
    pub rows: Vec<ChainRow>,
    /// Chains matching the filter, over all pages.
    pub total: i64,
    /// Chains per status, over the whole database (for the filter tabs).
    pub by_status: BTreeMap<String, i64>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct StageProgress {
    /// The newest iteration reported (of the current attempt while running).
    pub iteration: i64,
    /// The stage's `settings.iterations`.
    pub total: i64,
    /// Iterations per second over the last minute of the current lease.
    pub rate: Option<f64>,
    /// Seconds left at that rate.
    pub eta_seconds: Option<f64>,
    /// The worker of the newest attempt (running it, or the one that ran it).
    pub worker: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct WorkerRow {
    pub id: String,
    pub name: String,
    pub host: Option<String>,
    pub cores: Option<i64>,
    pub version: Option<String>,
    /// Its placement labels as `key=value` (a bare `key` alone), in key order.
    pub labels: Vec<String>,
    pub last_seen_at: i64,
    /// `busy` (holds a lease), `idle` (seen within a lease period) or `offline`.
    pub status: &'static str,
    pub chain_id: Option<String>,
    pub chain_name: Option<String>,
    pub stage: Option<String>,
    pub rate: Option<f64>,
}

/// A stage's iteration count from its stored config.
fn total_iterations(stage: &Stage) -> i64 {
    stage
        .stage_config()
        .map_or(0, |c| c.settings.iterations as i64)
}

impl Store {
    /// One page (`page` from 0) of chains, newest first, optionally of one status.
    pub async fn chain_listing(
        &self,
        status: Option<&str>,
        page: u32,
        per_page: u32,
    ) -> StoreResult<ChainListing> {
        // N.B. two statements, not `($1 IS NULL OR status = $1)`: with the OR, SQLite walked
        // every chain (and read its spec) to filter a status page; by itself the filter pages
        // along `chains_by_status (status, id)`.
        let query = match status {
            Some(_) => {
                "SELECT id, name, status, created_at, spec FROM chains
                 WHERE status = $1 ORDER BY id DESC LIMIT $2 OFFSET $3"
            }
            None => {
                "SELECT id, name, status, created_at, spec FROM chains
                 WHERE $1 IS NULL ORDER BY id DESC LIMIT $2 OFFSET $3"
            }
        };
        let chains: Vec<(String, String, String, i64, String)> = sqlx::query_as(query)
            .bind(status)
            .bind(i64::from(per_page))
            .bind(i64::from(page) * i64::from(per_page))
            .fetch_all(&self.pool)
            .await?;
        let by_status: BTreeMap<String, i64> = sqlx::query_as::<_, (String, i64)>(
            "SELECT status, COUNT(*) FROM chains GROUP BY status",
        )
        .fetch_all(&self.pool)
        .await?
        .into_iter()
        .collect();
        let total = match status {
            Some(s) => by_status.get(s).copied().unwrap_or(0),
            None => by_status.values().sum(),
        };
        if chains.is_empty() {
            return Ok(ChainListing {
                rows: Vec::new(),
                total,
                by_status,
            });
        }
        let ids = serde_json::to_string(&chains.iter().map(|c| &c.0).collect::<Vec<_>>())
            .expect("strings serialize");
        // N.B. the page's ids are bound as one parameter, a JSON array.
        let page_ids = self.engine.json_strings("$1");
        let stages: Vec<(String, String, StageStatus, Option<String>)> = sqlx::query_as(&format!(
            "SELECT s.chain_id, s.name, s.status, w.name FROM stages s
             LEFT JOIN leases l ON l.id = s.current_lease AND l.status = 'active'
             LEFT JOIN workers w ON w.id = l.worker_id
             WHERE s.chain_id IN ({page_ids}) ORDER BY s.chain_id, s.position"
        ))
        .bind(&ids)
        .fetch_all(&self.pool)
        .await?;
        // Best val_unseen SR per stage and model key: S1 names its points without a model
        // (`$2`), S2–S4 with it (`{model}/$2`).
        let sr = MetricKey::validation(None, "val_unseen", "sr")
            .expect("R2R's split and metric")
            .to_string();
        let packs: Vec<(String, String, String, String)> = sqlx::query_as(&format!(
            "SELECT s.chain_id, s.teacher, p.key, p.points FROM stages s
             JOIN leases l ON l.stage_id = COALESCE(s.cached_from, s.id)
             JOIN metric_packs p ON p.lease_id = l.id
                 AND p.key IN ($2, s.teacher || '/' || $2, s.student || '/' || $2)
             WHERE s.chain_id IN ({page_ids})"
        ))
        .bind(&ids)
        .bind(&sr)
        .fetch_all(&self.pool)
        .await?;
        let mut best: HashMap<(&str, String), f64> = HashMap::new();
        for (chain, teacher, key, text) in &packs {
            let model = match key.parse::<MetricKey>() {
                Ok(MetricKey { model: Some(m), .. }) => m,
                _ => teacher.clone(),
            };
            let pack_best = unpack(text)?.into_iter().map(|(_, v)| v).reduce(f64::max);
            if let Some(v) = pack_best {
                let e = best.entry((chain.as_str(), model)).or_insert(v);
                *e = e.max(v);
            }
        }
        let rows = chains
            .iter()
            .map(|(id, name, status, created_at, spec)| {
                let mine: Vec<_> = stages.iter().filter(|s| &s.0 == id).collect();
                let running = mine.iter().find(|s| s.2 == StageStatus::Running);
                let models = serde_json::from_str::<ChainSpec>(spec)
                    .map(|s| s.chain)
                    .unwrap_or_default();
                ChainRow {
                    id: id.clone(),
                    name: name.clone(),
                    status: status.clone(),
                    created_at: *created_at,
                    stages_done: mine
                        .iter()
                        .filter(|s| s.2 == StageStatus::Succeeded)
                        .count() as i64,
                    stages_total: mine.len() as i64,
                    current_stage: running.map(|s| s.1.clone()),
                    current_worker: running.and_then(|s| s.3.clone()),
                    best_sr: models
                        .into_iter()
                        .map(|m| {
                            let v = best.get(&(id.as_str(), m.clone())).copied();
                            (m, v)
                        })
                        .collect(),
                }
            })
            .collect();
        Ok(ChainListing {
            rows,
            total,
            by_status,
        })
    }

    /// Progress of each stage of `chain`, by stage id.
    pub async fn stage_progress(
        &self,
        chain: &ChainDetail,
    ) -> StoreResult<HashMap<String, StageProgress>> {
        let now = now_ms();
        let mut out = HashMap::new();
        for stage in &chain.stages {
            let total = total_iterations(stage);
            let mut p = StageProgress {
                total,
                ..StageProgress::default()
            };
            if stage.attempt > 0 {
                // The worker of the newest attempt: running it now, or the one that ran it.
                let worker: Option<(String,)> = sqlx::query_as(
                    "SELECT w.name FROM leases l JOIN workers w ON w.id = l.worker_id
                     WHERE l.stage_id = $1 ORDER BY l.attempt DESC LIMIT 1",
                )
                .bind(&stage.id)
                .fetch_optional(&self.pool)
                .await?;
                p.worker = worker.map(|w| w.0);
            }
            match (stage.status, &stage.current_lease) {
                (StageStatus::Succeeded, _) => p.iteration = total,
                (StageStatus::Running, Some(lease)) => {
                    let newest: Option<(i64,)> = sqlx::query_as(
                        "SELECT max_iteration FROM metric_batches WHERE lease_id = $1
                         ORDER BY received_at DESC, max_iteration DESC LIMIT 1",
                    )
                    .bind(lease)
                    .fetch_optional(&self.pool)
                    .await?;
                    p.iteration = newest.map_or(0, |r| r.0);
                    p.rate = self.lease_rate(lease, now).await?;
                    p.eta_seconds = p.rate.map(|r| (total - p.iteration).max(0) as f64 / r);
                }
                _ => {}
            }
            out.insert(stage.id.clone(), p);
        }
        Ok(out)
    }

    /// The workers, most recently seen first, with their current lease's stage and rate.
    /// `offline_after_ms`: not seen for this long (a lease period) means offline.
    pub async fn worker_rows(&self, offline_after_ms: i64) -> StoreResult<Vec<WorkerRow>> {
        let now = now_ms();
        type Row = (
            String,
            String,
            Option<String>,
            Option<i64>,
            Option<String>,
            i64,
            Option<String>,
            Option<String>,
            Option<String>,
            Option<String>,
            String,
        );
        let rows: Vec<Row> = sqlx::query_as(
            "SELECT w.id, w.name, w.host, w.cores, w.version, w.last_seen_at,
                    l.id, c.id, c.name, s.name, w.labels
             FROM workers w
             LEFT JOIN leases l ON l.worker_id = w.id AND l.status = 'active'
             LEFT JOIN stages s ON s.id = l.stage_id
             LEFT JOIN chains c ON c.id = s.chain_id
             ORDER BY w.last_seen_at DESC, w.id",
        )
        .fetch_all(&self.pool)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for (
            id,
            name,
            host,
            cores,
            version,
            last_seen_at,
            lease,
            chain_id,
            chain_name,
            stage,
            labels,
        ) in rows
        {
            let labels: std::collections::BTreeMap<String, String> = serde_json::from_str(&labels)
                .map_err(|e| StoreError::Corrupt(format!("worker {id} labels: {e}")))?;
            let labels = icod_api::placement::label_texts(&labels);
            let rate = match &lease {
                Some(lease) => self.lease_rate(lease, now).await?,
                None => None,
            };
            let status = if lease.is_some() {
                "busy"
            } else if now - last_seen_at <= offline_after_ms {
                "idle"
            } else {
                "offline"
            };
            out.push(WorkerRow {
                id,
                name,
                host,
                cores,
                version,
                labels,
                last_seen_at,
                status,
                chain_id,
                chain_name,
                stage,
                rate,
            });
        }
        Ok(out)
    }

    /// Iterations per second of a lease over the last [`RATE_WINDOW_MS`]: from the first to
    /// the last point stored in that window.
    async fn lease_rate(&self, lease: &str, now: i64) -> StoreResult<Option<f64>> {
        let r: (Option<i64>, Option<i64>, Option<i64>, Option<i64>) = sqlx::query_as(
            "SELECT MIN(min_iteration), MAX(max_iteration), MIN(received_at), MAX(received_at)
             FROM metric_batches WHERE lease_id = $1 AND received_at >= $2",
        )
        .bind(lease)
        .bind(now - RATE_WINDOW_MS)
        .fetch_one(&self.pool)
        .await?;
        Ok(match r {
            (Some(i0), Some(i1), Some(t0), Some(t1)) if t1 > t0 && i1 > i0 => {
                Some((i1 - i0) as f64 / ((t1 - t0) as f64 / 1000.0))
            }
            _ => None,
        })
    }
}
