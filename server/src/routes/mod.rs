//! The HTTP surface. Handlers stay thin: extract (auth first, body last), call the store, wrap
//! the answer. Each area has its own `router()`; [`app`] merges them.

mod chains;
mod checkpoints;
mod evaluations;
mod events;
mod health;
mod leases;
mod openapi;
mod prometheus;
mod stages;
mod tokens;
mod weights;
mod workers;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::task::Poll;

use axum::body::{Body, HttpBody};
use axum::extract::{DefaultBodyLimit, Request};
use axum::http::{header, HeaderValue, Uri};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::{Extension, Router};
use futures_util::StreamExt;
use tower_http::trace::TraceLayer;
use utoipa::OpenApi as _;
use utoipa_axum::router::OpenApiRouter;

use crate::error::ApiError;
use crate::state::AppState;

/// Every route, with its OpenAPI description: the one table both the router and the document
/// are built from.
fn api() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(openapi::Base::openapi())
        .merge(health::router())
        .merge(tokens::router())
        .merge(chains::router())
        .merge(workers::router())
        .merge(leases::router())
        .merge(evaluations::router())
        .merge(checkpoints::router())
        .merge(weights::router())
        .merge(stages::router())
        .merge(events::router())
        .merge(prometheus::router())
        .merge(openapi::router())
}

/// The OpenAPI document `GET /api/openapi.json` serves.
pub fn openapi_document() -> utoipa::openapi::OpenApi {
    let mut doc = api().split_for_parts().1;
    doc.info.version = env!("CARGO_PKG_VERSION").to_string();
    doc
}

/// The whole application, without a socket (tests can drive it with `oneshot`).
pub fn app(state: AppState) -> Router {
    let limit = state.config.max_json_bytes;
    let (router, _) = api().split_for_parts();
    let doc = openapi_document()
        .to_json()
        .expect("the OpenAPI document serializes");
    router
        .merge(crate::dashboard::router())
        .layer(Extension(openapi::Document(Arc::new(doc))))
        .fallback(|uri: Uri| async move { ApiError::NoRoute(uri.path().to_string()) })
        .method_not_allowed_fallback(|| async { ApiError::MethodNotAllowed })
        // N.B. applies to the buffering extractors (JSON); the checkpoint upload reads the raw
        // body and enforces its own, larger limit while streaming.
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn(close_if_body_unread))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

/// Answers `Connection: close` when a handler responded without reading the whole request
/// body (a 413, a stale lease refused before its upload was read).
///
/// N.B. hyper then closes the connection instead of reading the rest, but says nothing; a
/// client pooling connections would send its next request on the closed one and fail.
async fn close_if_body_unread(req: Request, next: Next) -> Response {
    if req.body().is_end_stream() {
        return next.run(req).await;
    }
    let finished = Arc::new(AtomicBool::new(false));
    let flag = finished.clone();
    let req = req.map(|body| {
        let end = futures_util::stream::poll_fn(move |_| {
            flag.store(true, Ordering::Relaxed);
            Poll::Ready(None)
        });
        Body::from_stream(body.into_data_stream().chain(end))
    });
    let mut response = next.run(req).await;
    if !finished.load(Ordering::Relaxed) {
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    response
}
