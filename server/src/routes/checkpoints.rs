use axum::body::Body;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use uuid::Uuid;

use crate::auth::AnyRole;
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
    let (len, stream) = state
        .blobs
        .read_verified(&checkpoint.sha256)
        .await
        .map_err(ApiError::Io)?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_LENGTH, len.to_string()),
            (
                header::HeaderName::from_static("x-icod-sha256"),
                checkpoint.sha256.clone(),
            ),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}
