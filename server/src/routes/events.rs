//! `GET /api/v1/events`: Server-Sent Events for chain and stage status changes and progress
//! (see [`crate::events`] for what is sent and how ids work). Any token may listen.

use std::convert::Infallible;

use axum::extract::State;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use futures_util::Stream;
use tokio::sync::broadcast::error::RecvError;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::AnyRole;
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(events))
}

/// Each event is `event: chain|stage|progress`, `id: N`, `data: {json}`. A subscriber too slow
/// to keep up gets `event: lagged` with how many it missed. The stream ends when the server
/// shuts down (or graceful shutdown would wait for it forever).
#[utoipa::path(
    get,
    path = "/api/v1/events",
    tag = "observability",
    responses((status = 200, description = "Server-Sent Events: `event: chain|stage|progress`, `id: N`, `data: <Event as JSON>`", content_type = "text/event-stream", body = crate::events::Event), (status = "4XX", description = "Refused: see the error's code, message and field", body = crate::error::ErrorBody))
)]
pub(crate) async fn events(
    State(state): State<AppState>,
    _: AnyRole,
) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>>> {
    let rx = state.store.events.subscribe();
    let stream = futures_util::stream::unfold(
        (rx, state.shutdown.clone()),
        |(mut rx, shutdown)| async move {
            let next = tokio::select! {
                next = rx.recv() => next,
                _ = shutdown.cancelled() => return None,
            };
            let event = match next {
                Ok(e) => SseEvent::default()
                    .id(e.id.to_string())
                    .event(e.body.kind())
                    .json_data(&e)
                    .unwrap_or_else(|err| {
                        tracing::error!(error = %err, "event does not serialize");
                        SseEvent::default().event("error")
                    }),
                Err(RecvError::Lagged(missed)) => SseEvent::default()
                    .event("lagged")
                    .data(format!("{{\"missed\":{missed}}}")),
                Err(RecvError::Closed) => return None,
            };
            Some((Ok(event), (rx, shutdown)))
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::default())
}
