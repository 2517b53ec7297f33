//! Registered workers: registration (each worker gets its own key), lookup by key, the list.

use std::collections::BTreeMap;

use serde::Deserialize;
use sqlx::AnyConnection;

use super::tokens::{generate_key, hash_secret};
use super::{new_id, now_ms, Store, StoreError, StoreResult};

pub use icod_api::placement::WorkerFacts;
pub use icod_api::views::{Registered, Worker};

/// What a worker says about itself when it registers; everything but the name is optional.
#[derive(Debug, Clone, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WorkerInfo {
    /// For people: usually the host name. 1-128 characters, trimmed (so not blank).
    #[schema(min_length = 1, max_length = 128, pattern = r"\S")]
    pub name: String,
    #[serde(default)]
    #[schema(min_length = 1, max_length = 128, pattern = r"\S")]
    pub host: Option<String>,
    #[serde(default)]
    #[schema(minimum = 1, maximum = 65_536)]
    pub cores: Option<u32>,
    #[serde(default)]
    #[schema(minimum = 1, maximum = 1_099_511_627_776_u64)]
    pub memory_mib: Option<u64>,
    #[serde(default)]
    #[schema(min_length = 1, max_length = 128, pattern = r"\S")]
    pub version: Option<String>,
    /// Free-form labels for placement (`icod worker --label`): key → value, `""` for a bare
    /// label. At most 64.
    #[serde(default)]
    pub labels: BTreeMap<String, String>,
}

/// At most this many labels per worker.
const MAX_LABELS: usize = 64;

/// Records that worker `id` was heard from at `now` (a grant, a heartbeat).
pub(crate) async fn mark_seen(conn: &mut AnyConnection, id: &str, now: i64) -> StoreResult<()> {
    sqlx::query("UPDATE workers SET last_seen_at = $2 WHERE id = $1")
        .bind(id)
        .bind(now)
        .execute(conn)
        .await?;
    Ok(())
}

/// The columns a [`Worker`] is read from.
const WORKER_COLUMNS: &str =
    "id, name, host, cores, memory_mib, version, labels, registered_at, last_seen_at";

/// Records that worker `id` was heard from at `now`, as [`mark_seen`] does, and returns what
/// it registered that placement compares with; `None` for no such worker. One statement for
/// both, as a grant needs both (issue 19: grant latency is bound by round trips on PostgreSQL).
pub(crate) async fn seen_facts(
    conn: &mut AnyConnection,
    id: &str,
    now: i64,
) -> StoreResult<Option<WorkerFacts>> {
    let worker = sqlx::query_as::<_, Worker>(&format!(
        "UPDATE workers SET last_seen_at = $2 WHERE id = $1 RETURNING {WORKER_COLUMNS}"
    ))
    .bind(id)
    .bind(now)
    .fetch_optional(conn)
    .await?;
    Ok(worker.map(|w| w.facts()))
}

impl Store {
    /// The worker that holds `key` and the token it registered with; `None` for a key no
    /// worker holds (a new database: the worker must register again).
    pub async fn worker_by_key(&self, key: &str) -> StoreResult<Option<(String, String)>> {
        Ok(
            sqlx::query_as("SELECT id, token_id FROM workers WHERE key_hash = $1")
                .bind(hash_secret(key))
                .fetch_optional(&self.pool)
                .await?,
        )
    }

    pub async fn register_worker(
        &self,
        info: &WorkerInfo,
        token_id: &str,
    ) -> StoreResult<Registered> {
        let text = |field: &str, v: Option<&str>, min: usize| -> StoreResult<Option<String>> {
            let Some(v) = v.map(str::trim) else {
                return Ok(None);
            };
            if v.chars().count() < min || v.chars().count() > 128 {
                return Err(StoreError::Invalid {
                    field: field.into(),
                    message: format!("must be {min}-128 characters"),
                });
            }
            Ok(Some(v.to_string()))
        };
        let name = text("name", Some(&info.name), 1)?.expect("given");
        let host = text("host", info.host.as_deref(), 1)?;
        let version = text("version", info.version.as_deref(), 1)?;
        if let Some(c) = info.cores {
            if !(1..=65_536).contains(&c) {
                return Err(StoreError::Invalid {
                    field: "cores".into(),
                    message: format!("must be in 1..=65536, got {c}"),
                });
            }
        }
        if let Some(m) = info.memory_mib {
            if !(1..=1 << 40).contains(&m) {
                return Err(StoreError::Invalid {
                    field: "memory_mib".into(),
                    message: format!("must be in 1..=2^40, got {m}"),
                });
            }
        }
        if info.labels.len() > MAX_LABELS {
            return Err(StoreError::Invalid {
                field: "labels".into(),
                message: format!("at most {MAX_LABELS} labels, got {}", info.labels.len()),
            });
        }
        for (key, value) in &info.labels {
            icod_api::placement::check_label(key, value).map_err(|e| StoreError::Invalid {
                field: format!("labels.{}", e.key),
                message: e.message,
            })?;
        }
        let labels = serde_json::to_string(&info.labels).expect("strings serialize");
        let now = now_ms();
        let worker = Worker {
            id: new_id(),
            name,
            host,
            cores: info.cores.map(i64::from),
            memory_mib: info.memory_mib.map(|m| m as i64),
            version,
            labels: info.labels.clone(),
            registered_at: now,
            last_seen_at: now,
        };
        let key = generate_key("icodw_");
        let key_hash = hash_secret(&key);
        sqlx::query(
            "INSERT INTO workers (id, name, token_id, registered_at, last_seen_at, host, cores,
                                  memory_mib, version, key_hash, labels)
             VALUES ($1, $2, $3, $4, $4, $5, $6, $7, $8, $9, $10)",
        )
        .bind(&worker.id)
        .bind(&worker.name)
        .bind(token_id)
        .bind(now)
        .bind(&worker.host)
        .bind(worker.cores)
        .bind(worker.memory_mib)
        .bind(&worker.version)
        .bind(&key_hash)
        .bind(&labels)
        .execute(&self.pool)
        .await?;
        Ok(Registered { worker, key })
    }

    /// Every registered worker, most recently seen first.
    pub async fn workers(&self) -> StoreResult<Vec<Worker>> {
        Ok(sqlx::query_as::<_, Worker>(&format!(
            "SELECT {WORKER_COLUMNS} FROM workers ORDER BY last_seen_at DESC, id"
        ))
        .fetch_all(&self.pool)
        .await?)
    }

    /// Records that worker `id` was heard from now, outside any other write: a lease poll that
    /// found nothing (a grant records it itself), so that a worker waiting for work shows as
    /// idle rather than offline.
    pub async fn worker_seen(&self, id: &str) -> StoreResult<()> {
        let mut tx = self.write().await?;
        mark_seen(&mut tx, id, now_ms()).await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn worker_exists(&self, id: &str) -> StoreResult<bool> {
        let row: Option<(i64,)> = sqlx::query_as("SELECT 1 FROM workers WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.is_some())
    }
}
