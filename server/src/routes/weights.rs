//! Weights uploaded to start a model from (issue 18): a chain spec's `models.X.init` names
//! the id `POST /api/v1/weights` returns, and the workers that run the model's first stage
//! fetch the bytes like any checkpoint's.

use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use icod_api::lease::Weights;
use serde::Deserialize;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::{Admin, AnyRole};
use crate::error::{ApiError, ApiResult, AppJson, AppPath, AppQuery};
use crate::routes::checkpoints::{
    blob_response, check_announced_sha256, receive_verified, refuse_announced_too_large,
};
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(upload))
        .routes(routes!(detail))
        .routes(routes!(blob))
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct UploadQuery {
    /// The file's name, for people (1-255 bytes, no `/`).
    #[param(min_length = 1, max_length = 255)]
    name: String,
    /// The body's sha256, 64 lowercase hex digits.
    #[param(pattern = "^[0-9a-f]{64}$")]
    sha256: String,
}

/// Streams the body to a temp file while hashing it; stores it only when the hash matches the
/// announced one. What the file holds is checked by the worker that loads it (the stage fails
/// with the reason, naming the tensor).
#[utoipa::path(
    post,
    path = "/api/v1/weights",
    tag = "checkpoints",
    params(UploadQuery),
    request_body(content = crate::routes::openapi::Bytes, content_type = "application/octet-stream", description = "The weights file's bytes, streamed; they must hash to `sha256`"),
    responses((status = 201, body = Weights), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn upload(
    State(state): State<AppState>,
    _: Admin,
    AppQuery(q): AppQuery<UploadQuery>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<(StatusCode, AppJson<Weights>)> {
    if q.name.is_empty() || q.name.len() > 255 || q.name.contains(['/', '\0']) {
        return Err(ApiError::invalid(
            "name",
            "must be 1-255 bytes without '/' or NUL",
        ));
    }
    check_announced_sha256(&q.sha256)?;
    refuse_announced_too_large(&state, &headers, "weights file")?;
    let mut received = receive_verified(&state, body, &q.sha256, "weights file").await?;
    let blobs = state.blobs.clone();
    let (sha256, size) = (received.sha256.clone(), received.size);
    let weights = state
        .store
        .record_weights(&q.name, &sha256, size, blobs.publish(&mut received))
        .await?;
    tracing::info!(id = %weights.id, name = %weights.name, sha256 = %weights.sha256, size, "weights stored");
    Ok((StatusCode::CREATED, AppJson(weights)))
}

#[utoipa::path(
    get,
    path = "/api/v1/weights/{id}",
    tag = "checkpoints",
    params(("id" = uuid::Uuid, Path, description = "The upload's id")),
    responses((status = 200, body = Weights), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn detail(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<AppJson<Weights>> {
    Ok(AppJson(state.store.weights(&id.to_string()).await?))
}

#[utoipa::path(
    get,
    path = "/api/v1/weights/{id}/blob",
    tag = "checkpoints",
    params(("id" = uuid::Uuid, Path, description = "The upload's id")),
    responses((status = 200, description = "The file's bytes; `x-icod-sha256` carries their hash", content_type = "application/octet-stream", body = crate::routes::openapi::Bytes), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
async fn blob(
    State(state): State<AppState>,
    _: AnyRole,
    AppPath(id): AppPath<Uuid>,
) -> ApiResult<Response> {
    let weights = state.store.weights(&id.to_string()).await?;
    blob_response(&state, &weights.sha256).await
}
