//! The dashboard's static files, compiled into the binary.

use axum::extract::Path;
use axum::http::header::{CACHE_CONTROL, CONTENT_TYPE};
use axum::response::{IntoResponse, Response};

use crate::error::ApiError;

const FILES: [(&str, &str, &str); 4] = [
    (
        "uplot.js",
        "text/javascript; charset=utf-8",
        include_str!("../../../web/assets/vendor/uplot/uPlot.iife.min.js"),
    ),
    (
        "uplot.css",
        "text/css; charset=utf-8",
        include_str!("../../../web/assets/vendor/uplot/uPlot.min.css"),
    ),
    (
        "dashboard.js",
        "text/javascript; charset=utf-8",
        include_str!("../../../web/assets/dashboard.js"),
    ),
    (
        "dashboard.css",
        "text/css; charset=utf-8",
        include_str!("../../../web/assets/dashboard.css"),
    ),
];

pub async fn asset(Path(file): Path<String>) -> Response {
    match FILES.iter().find(|(name, _, _)| *name == file) {
        Some((_, mime, body)) => (
            [
                (CONTENT_TYPE, *mime),
                // N.B. short: a new binary may serve new assets under the same names.
                (CACHE_CONTROL, "public, max-age=300"),
            ],
            *body,
        )
            .into_response(),
        None => ApiError::NoRoute(format!("/assets/{file}")).into_response(),
    }
}
