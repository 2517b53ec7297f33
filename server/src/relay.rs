//! Events and wake-ups across servers on one PostgreSQL database. A commit that emits events
//! sends them with `NOTIFY` on [`EVENTS_CHANNEL`], inside its transaction
//! ([`crate::store::Store::commit`]); PostgreSQL delivers them when, and only if, it commits,
//! to every listening server in commit order. Each server relays what it hears: to its own
//! `GET /api/v1/events` subscribers (so a dashboard behind a load balancer sees every server's
//! changes, each once) and, when an event of another server's commit may make a stage ready,
//! to its long-polling workers (who would otherwise learn of it at their next periodic look, a
//! second later).
//!
//! SQLite has one server, whose commits publish their events and wake its waiters directly.

use std::convert::Infallible;
use std::time::Duration;

use sqlx::postgres::PgListener;
use tokio_util::sync::CancellationToken;

use crate::events::EventBody;
use crate::store::Store;

/// The PostgreSQL notification channel of committed events; a payload is a JSON array of
/// [`EventBody`].
pub const EVENTS_CHANNEL: &str = "icod_events";

/// PostgreSQL refuses a payload of 8000 bytes or more; events are packed into payloads below
/// this.
const PAYLOAD_LIMIT: usize = 7000;

/// `events` as the payloads of as few notifications as fit: JSON arrays, each under
/// [`PAYLOAD_LIMIT`] bytes unless one event alone is larger (none is: they carry ids, names
/// and numbers).
pub fn payloads(events: &[EventBody]) -> Vec<String> {
    let mut out = Vec::new();
    let mut current = String::new();
    for event in events {
        let json = serde_json::to_string(event).expect("events serialize");
        if !current.is_empty() && current.len() + json.len() + 2 > PAYLOAD_LIMIT {
            current.push(']');
            out.push(std::mem::take(&mut current));
        }
        current.push(if current.is_empty() { '[' } else { ',' });
        current.push_str(&json);
    }
    if !current.is_empty() {
        current.push(']');
        out.push(current);
    }
    out
}

/// A connection listening on [`EVENTS_CHANNEL`]: made before the server serves, so that
/// every event committed after that reaches this server's subscribers.
pub struct Relay {
    listener: PgListener,
    url: String,
}

impl Relay {
    pub async fn connect(url: &str) -> Result<Relay, sqlx::Error> {
        Ok(Relay {
            listener: listen(url).await?,
            url: url.to_string(),
        })
    }

    /// Publishes what it hears to `store`'s event subscribers and wakes its lease waiters for
    /// other servers' commits, until `shutdown`. A lost connection is opened again; as events
    /// committed meanwhile were not heard, the subscribers' streams are ended then
    /// ([`crate::events::EventBus::end_streams`]): their clients reconnect and read the current
    /// state, as after a restart. A wake-up missed costs a waiter at most its periodic look.
    pub async fn run(self, store: Store, shutdown: CancellationToken) {
        let Relay { mut listener, url } = self;
        loop {
            tokio::select! {
                Err(e) = relay(&store, &mut listener) => {
                    tracing::warn!(error = %e, "events from other servers stopped; retrying");
                }
                _ = shutdown.cancelled() => return,
            }
            listener = loop {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                    _ = shutdown.cancelled() => return,
                }
                match listen(&url).await {
                    Ok(listener) => break listener,
                    Err(e) => tracing::warn!(error = %e, "cannot listen for events; retrying"),
                }
            };
            store.events.end_streams();
            store.ready.notify_waiters();
        }
    }
}

async fn listen(url: &str) -> Result<PgListener, sqlx::Error> {
    let mut listener = PgListener::connect(url).await?;
    listener.listen(EVENTS_CHANNEL).await?;
    tracing::info!(channel = EVENTS_CHANNEL, "relaying the database's events");
    Ok(listener)
}

/// Relays notifications until the connection fails.
async fn relay(store: &Store, listener: &mut PgListener) -> Result<Infallible, sqlx::Error> {
    loop {
        let notification = listener.recv().await?;
        let events: Vec<EventBody> = match serde_json::from_str(notification.payload()) {
            Ok(events) => events,
            Err(e) => {
                tracing::error!(error = %e, payload = notification.payload(), "an event notification does not parse");
                continue;
            }
        };
        // N.B. this server's own commits woke its waiters when they committed
        // ([`Store::commit`]); a second wake-up would set every poll looking again while the
        // first to look is granting (issue 19: grant latency).
        let wake = events.iter().any(EventBody::may_ready_a_stage)
            && !store.is_own_backend(notification.process_id());
        store.events.publish(events).await;
        if wake {
            store.ready.notify_waiters();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use icod_api::status::ChainStatus;

    #[test]
    fn events_are_packed_into_payloads_postgres_accepts_and_come_back_whole() {
        let events: Vec<EventBody> = (0..500)
            .map(|i| EventBody::Chain {
                chain_id: format!("{i:036}"),
                status: ChainStatus::Running,
            })
            .collect();
        let packed = payloads(&events);
        assert!(packed.len() > 1, "500 events do not fit one payload");
        assert!(packed.iter().all(|p| p.len() < PAYLOAD_LIMIT));
        let back: Vec<EventBody> = packed
            .iter()
            .flat_map(|p| serde_json::from_str::<Vec<EventBody>>(p).unwrap())
            .collect();
        assert_eq!(back, events);
        assert!(payloads(&[]).is_empty());
    }
}
