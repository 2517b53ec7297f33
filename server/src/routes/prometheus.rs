//! `GET /metrics`: Prometheus text exposition (format 0.0.4), written by hand: ten lines do not
//! need a metrics crate.
//!
//! Auth: any token (reader is enough), like every other read. The numbers say how busy the lab
//! is, which is not for anyone on the network; Prometheus sends one with
//! `authorization: { credentials: <reader token> }` in its scrape config.

use std::fmt::Write;

use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::AnyRole;
use crate::error::ApiResult;
use crate::state::AppState;
use crate::store::stats::Stats;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(metrics))
}

pub(crate) const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

#[utoipa::path(
    get,
    path = "/metrics",
    tag = "observability",
    responses((status = 200, description = "Prometheus text exposition format 0.0.4", content_type = "text/plain; version=0.0.4", body = String), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
pub(crate) async fn metrics(
    State(state): State<AppState>,
    _: AnyRole,
) -> ApiResult<impl IntoResponse> {
    let stats = state.store.stats().await?;
    Ok(([(header::CONTENT_TYPE, CONTENT_TYPE)], render(&stats)))
}

/// The exposition text for `stats`.
pub fn render(s: &Stats) -> String {
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, samples: &[(&str, String)]| {
        // N.B. writing to a String cannot fail.
        let _ = writeln!(out, "# HELP {name} {help}");
        let _ = writeln!(out, "# TYPE {name} {kind}");
        for (suffix, value) in samples {
            let _ = writeln!(out, "{name}{suffix} {value}");
        }
    };
    metric(
        "icod_queue_depth",
        "gauge",
        "Stages queued, ready or still waiting for their dependencies.",
        &[("", s.queued_stages.to_string())],
    );
    metric(
        "icod_ready_stages",
        "gauge",
        "Queued stages a worker could be granted now.",
        &[("", s.ready_stages.to_string())],
    );
    metric(
        "icod_live_leases",
        "gauge",
        "Leases currently held by workers.",
        &[("", s.live_leases.to_string())],
    );
    metric(
        "icod_lease_expiries_total",
        "counter",
        "Leases that expired because their worker stopped heartbeating.",
        &[("", s.lease_expiries.to_string())],
    );
    metric(
        "icod_stage_duration_seconds",
        "summary",
        "Wall time of stages that succeeded through a worker, first grant to success.",
        &[
            ("_sum", format!("{:.3}", s.stage_durations_sum_seconds)),
            ("_count", s.stage_durations_count.to_string()),
        ],
    );
    metric(
        "icod_cached_stages_total",
        "counter",
        "Stages completed from the stage cache, without a lease.",
        &[("", s.cached_stages.to_string())],
    );
    metric(
        "icod_metric_points_total",
        "counter",
        "Metric points stored from workers' reports.",
        &[("", s.metric_points.to_string())],
    );
    out
}
