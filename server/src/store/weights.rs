//! Weights a model starts from (issue 18, `models.X.init`): files uploaded for it, and the
//! resolution of a spec's `init` id, which may name such an upload or a checkpoint the server
//! already stores (an earlier chain's S1 teacher, say).

use icod_api::lease::{InitWeights, Weights};
use icod_api::spec::{ChainSpec, StageKind};
use sqlx::AnyConnection;

use super::{new_id, now_ms, Store, StoreError, StoreResult};

/// What an `init` id names, and where its bytes are.
struct Resolved {
    sha256: String,
    size: i64,
    blob: String,
}

async fn resolve(conn: &mut AnyConnection, id: &str) -> StoreResult<Option<Resolved>> {
    let checkpoint: Option<(String, i64)> =
        sqlx::query_as("SELECT sha256, size FROM checkpoints WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *conn)
            .await?;
    if let Some((sha256, size)) = checkpoint {
        return Ok(Some(Resolved {
            sha256,
            size,
            blob: format!("/api/v1/checkpoints/{id}/blob"),
        }));
    }
    let upload: Option<(String, i64)> =
        sqlx::query_as("SELECT sha256, size FROM weights WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *conn)
            .await?;
    Ok(upload.map(|(sha256, size)| Resolved {
        sha256,
        size,
        blob: format!("/api/v1/weights/{id}/blob"),
    }))
}

/// The weights the models new in a stage start from: S1's model, S2/S4's student, when the
/// stage's config gives them an `init`.
pub(crate) async fn stage_init(
    conn: &mut AnyConnection,
    kind: StageKind,
    teacher: &str,
    student: Option<&str>,
    config: &icod_api::stage::StageConfig,
) -> StoreResult<Vec<InitWeights>> {
    let (model, spec) = match (kind, student, &config.student) {
        (StageKind::S1, _, _) => (teacher, &config.teacher),
        (StageKind::S2 | StageKind::S4, Some(s), Some(spec)) => (s, spec),
        _ => return Ok(Vec::new()),
    };
    let Some(id) = &spec.init else {
        return Ok(Vec::new());
    };
    // N.B. checked at submission; a row cannot disappear since, so this is a corrupt store.
    let r = resolve(conn, id).await?.ok_or_else(|| {
        StoreError::Corrupt(format!(
            "models.{model}.init names {id}, which is no checkpoint or weights any more"
        ))
    })?;
    Ok(vec![InitWeights {
        model: model.to_string(),
        id: id.clone(),
        sha256: r.sha256,
        size: r.size,
        blob: r.blob,
    }])
}

impl Store {
    /// Records weights whose blob `publish` puts in place; the row is written only if it did
    /// (see [`Store::record_checkpoint`] for why it runs before the transaction).
    pub async fn record_weights(
        &self,
        name: &str,
        sha256: &str,
        size: u64,
        publish: impl std::future::Future<Output = std::io::Result<()>>,
    ) -> Result<Weights, super::checkpoints::RecordError> {
        let id = new_id();
        let now = now_ms();
        let size = i64::try_from(size).map_err(|_| StoreError::Invalid {
            field: "body".into(),
            message: "larger than a database integer".into(),
        })?;
        publish
            .await
            .map_err(super::checkpoints::RecordError::Publish)?;
        let mut tx = self.write().await?;
        sqlx::query(
            "INSERT INTO weights (id, name, sha256, size, created_at) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(&id)
        .bind(name)
        .bind(sha256)
        .bind(size)
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(StoreError::from)?;
        tx.commit().await.map_err(StoreError::from)?;
        Ok(Weights {
            id,
            name: name.to_string(),
            sha256: sha256.to_string(),
            size,
            created_at: now,
        })
    }

    pub async fn weights(&self, id: &str) -> StoreResult<Weights> {
        sqlx::query_as::<_, Weights>(
            "SELECT id, name, sha256, size, created_at FROM weights WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("weights", id))
    }

    /// Refuses a spec whose `init` names nothing this server stores: on a server `init` is the
    /// id of a checkpoint or of uploaded weights (`icod submit` uploads a local file and puts its
    /// id there). The error names the field.
    pub async fn check_inits(&self, spec: &ChainSpec) -> StoreResult<()> {
        let mut conn = self.pool.acquire().await?;
        for (name, model) in &spec.models {
            let Some(id) = &model.init else { continue };
            let field = format!("models.{name}.init");
            if uuid::Uuid::parse_str(id).is_err() {
                return Err(StoreError::Invalid {
                    field,
                    message: format!(
                        "{id:?} is not an id: on a server, init names a checkpoint or weights \
                         uploaded to POST /api/v1/weights (`icod submit` uploads a local file for you)"
                    ),
                });
            }
            if resolve(&mut conn, id).await?.is_none() {
                return Err(StoreError::Invalid {
                    field,
                    message: format!("no checkpoint or uploaded weights with id {id}"),
                });
            }
        }
        Ok(())
    }
}
