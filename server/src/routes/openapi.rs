//! `GET /api/openapi.json`: the OpenAPI 3 document of every route, generated from the
//! handlers' `#[utoipa::path]` annotations and the types they take and return. Needs no token:
//! it describes the API and holds nothing secret.
//!
//! Every route is registered through `utoipa_axum`'s `OpenApiRouter` (see [`super::api`]), so
//! the router that serves and the document that describes are built from one table and cannot
//! drift apart.

use std::sync::Arc;

use axum::http::header;
use axum::response::IntoResponse;
use axum::Extension;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(document))
}

/// Raw bytes in a request or response body: OpenAPI's `string` in `binary` format (a bare
/// `[u8]` would be documented as an array of integers). Only a schema; never built.
#[derive(utoipa::ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)]
pub(crate) struct Bytes(Vec<u8>);

/// The document as served, rendered once at start-up.
#[derive(Clone)]
pub(crate) struct Document(pub Arc<String>);

#[utoipa::path(
    get,
    path = "/api/openapi.json",
    tag = "observability",
    responses((status = 200, description = "This document", content_type = "application/json", body = Object)),
    security(())
)]
async fn document(Extension(doc): Extension<Document>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/json")],
        doc.0.as_str().to_owned(),
    )
}

/// What the document says beyond the routes: the title, the version, and how to authenticate.
#[derive(utoipa::OpenApi)]
#[openapi(
    info(
        title = "icod orchestrator",
        description = "Chains of teacher→student distillation stages, handed to workers under \
                       leases. Send `Authorization: Bearer <token>`; each route says which role \
                       it needs (admin, worker, or any token)."
    ),
    modifiers(&Bearer),
    security(("bearer" = []))
)]
pub(crate) struct Base;

struct Bearer;

impl utoipa::Modify for Bearer {
    fn modify(&self, api: &mut OpenApi) {
        api.components
            .get_or_insert_with(Default::default)
            .add_security_scheme(
                "bearer",
                SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
            );
    }
}
