use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::AnyRole;
use crate::blobs::{ReceiveError, Received};
use crate::error::{ApiError, ApiResult, AppJson, AppPath};
use crate::state::AppState;
use crate::store::checkpoints::CheckpointDetail;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(detail))
        .routes(routes!(blob))
}

#[utoipa::path(
    get,
    path = "/api/v1/checkpoints/{id}",
    tag = "checkpoints",
    params(("id" = uuid::Uuid, Path, description = "The checkpoint's id")),
    responses((status = 200, body = CheckpointDetail), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn detail(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<CheckpointDetail>> {
    Ok(AppJson(
        state.store.checkpoint_detail(&id.to_string()).await?,
    ))
}

/// Streams the bytes, hashing them on the way; a blob that no longer matches its hash cuts the
/// response short. `x-icod-sha256` lets the client verify too.
#[utoipa::path(
    get,
    path = "/api/v1/checkpoints/{id}/blob",
    tag = "checkpoints",
    params(("id" = uuid::Uuid, Path, description = "The checkpoint's id")),
    responses((status = 200, description = "The checkpoint's bytes; `x-icod-sha256` carries their hash", content_type = "application/octet-stream", body = crate::routes::openapi::Bytes), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn blob(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<Response> {
    let checkpoint = state.store.checkpoint(&id.to_string()).await?;
    blob_response(&state, &checkpoint.sha256).await
}

/// The bytes of the blob `sha256`, streamed and hashed on the way (a blob that no longer
/// matches its hash cuts the response short), with `x-icod-sha256` for the client to verify.
pub(super) async fn blob_response(state: &AppState, sha256: &str) -> ApiResult<Response> {
    let (len, stream) = state
        .blobs
        .read_verified(sha256)
        .await
        .map_err(ApiError::Io)?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_LENGTH, len.to_string()),
            (
                header::HeaderName::from_static("x-icod-sha256"),
                sha256.to_string(),
            ),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}

/// Refuses an upload whose announced `sha256` (a query parameter) is not one, before its body
/// is read.
pub(super) fn check_announced_sha256(sha256: &str) -> ApiResult<()> {
    if !crate::blobs::is_sha256(sha256) {
        return Err(ApiError::invalid(
            "sha256",
            "must be 64 lowercase hex digits",
        ));
    }
    Ok(())
}

/// Refuses an upload whose announced length is over the server's limit before reading it.
pub(super) fn refuse_announced_too_large(
    state: &AppState,
    headers: &HeaderMap,
    what: &str,
) -> ApiResult<()> {
    let limit = state.config.max_checkpoint_bytes;
    let announced = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if announced.is_some_and(|n| n > limit) {
        return Err(ApiError::TooLarge(format!(
            "{what} larger than the limit of {limit} bytes"
        )));
    }
    Ok(())
}

/// Who uploads what to a lease: a checkpoint or a candidate of one of the stage's models.
pub(super) struct LeaseUpload<'a> {
    pub lease_id: &'a str,
    pub worker_id: &'a str,
    pub model: &'a str,
    pub sha256: &'a str,
    /// What the bytes are, for the errors: "checkpoint", "candidate".
    pub what: &'a str,
}

/// Receives a lease's upload once its announced size is within the limit and the lease is
/// current and trains `model` (checked before the body is read), verified against its hash.
/// The route publishes it through the store, which checks the lease again.
pub(super) async fn receive_for_lease(
    state: &AppState,
    headers: &HeaderMap,
    body: Body,
    up: LeaseUpload<'_>,
) -> ApiResult<Received> {
    refuse_announced_too_large(state, headers, up.what)?;
    state
        .store
        .check_upload(up.lease_id, up.worker_id, up.model)
        .await?;
    receive_verified(state, body, up.sha256, up.what).await
}

/// Streams an upload's body into the blob store's temp directory while hashing it, and keeps
/// it (unpublished) only when it hashes to the announced `sha256`.
pub(super) async fn receive_verified(
    state: &AppState,
    body: Body,
    sha256: &str,
    what: &str,
) -> ApiResult<Received> {
    let received = state
        .blobs
        .receive(body, state.config.max_checkpoint_bytes)
        .await
        .map_err(|e| match e {
            ReceiveError::TooLarge(n) => {
                ApiError::TooLarge(format!("{what} larger than the limit of {n} bytes"))
            }
            ReceiveError::Body(e) => ApiError::BadRequest {
                message: format!("upload interrupted: {e}"),
                field: Some("body".into()),
            },
            ReceiveError::Io(e) => ApiError::Io(e),
        })?;
    if received.sha256 != sha256 {
        return Err(ApiError::invalid(
            "sha256",
            format!(
                "the body hashes to {}, not the announced {sha256}; nothing stored",
                received.sha256
            ),
        ));
    }
    Ok(received)
}
