use axum::extract::State;
use serde_json::{json, Value};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::error::{ApiResult, AppJson};
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(healthz))
}

/// Up and able to reach its database; needs no token.
#[utoipa::path(
    get,
    path = "/healthz",
    tag = "observability",
    responses((status = 200, description = "Up and able to reach its database", body = Object), (status = 500, description = "The database cannot be reached", body = crate::error::ErrorBody)),
    security(())
)]
async fn healthz(State(state): State<AppState>) -> ApiResult<AppJson<Value>> {
    sqlx::query("SELECT 1")
        .execute(&state.store.pool)
        .await
        .map_err(crate::store::StoreError::from)?;
    Ok(AppJson(json!({ "status": "ok" })))
}
