//! Live updates for `GET /api/v1/events`: chain and stage status changes and training progress.
//!
//! The store emits events after the transaction that made the change commits, so a subscriber
//! never sees a change that was rolled back. Every server on a PostgreSQL database sends every
//! event, whichever server's commit made it ([`crate::relay`]). Ids increase by one per event
//! within one server process, in commit order (see [`EventBus::commit`]); they start again at 1
//! after a restart and differ between servers, so they order events but are no resume cursor
//! (`Last-Event-ID` is not honoured: a client that reconnects reads the current state from the
//! API).

use icod_api::status::{ChainStatus, StageStatus};
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, Mutex};

use crate::clock::now_ms;

/// Events buffered for slow subscribers; one that falls further behind is told how many it
/// missed and goes on with the newest.
const CAPACITY: usize = 1024;

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Event {
    pub id: u64,
    /// Milliseconds since the Unix epoch.
    pub at: i64,
    #[serde(flatten)]
    pub body: EventBody,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum EventBody {
    Chain {
        chain_id: String,
        status: ChainStatus,
    },
    Stage {
        chain_id: String,
        stage_id: String,
        /// The plan's id, e.g. `s2:L>B`.
        stage: String,
        status: StageStatus,
        attempt: i64,
        /// Set when the stage succeeded from the cache: the stage whose outputs it reuses.
        #[serde(skip_serializing_if = "Option::is_none")]
        cached_from: Option<String>,
    },
    /// An evaluation job of a stage was queued, leased, finished or given up
    /// (`store::evaluations`).
    Evaluation {
        chain_id: String,
        stage_id: String,
        evaluation_id: String,
        status: icod_api::status::EvaluationStatus,
    },
    /// A batch of metric points was stored; `iteration` is the highest in the batch.
    Progress {
        chain_id: String,
        stage_id: String,
        lease_id: String,
        iteration: i64,
        points: usize,
    },
}

impl EventBody {
    /// Whether the change this announces may let a waiting worker lease a stage: a stage
    /// queued again or finished (its dependents may be ready), a chain queued or running (a
    /// submission, a lifted pause).
    pub fn may_ready_a_stage(&self) -> bool {
        match self {
            EventBody::Stage { status, .. } => {
                matches!(status, StageStatus::Queued | StageStatus::Succeeded)
            }
            EventBody::Chain { status, .. } => {
                matches!(status, ChainStatus::Queued | ChainStatus::Running)
            }
            // N.B. a queued evaluation is work for an idle worker, as a ready stage is.
            EventBody::Evaluation { status, .. } => {
                matches!(status, icod_api::status::EvaluationStatus::Queued)
            }
            EventBody::Progress { .. } => false,
        }
    }

    /// The SSE `event:` name.
    pub fn kind(&self) -> &'static str {
        match self {
            EventBody::Chain { .. } => "chain",
            EventBody::Stage { .. } => "stage",
            EventBody::Evaluation { .. } => "evaluation",
            EventBody::Progress { .. } => "progress",
        }
    }
}

#[derive(Debug)]
pub struct EventBus {
    /// Replaced by [`EventBus::end_streams`]; dropping the old one ends its subscriptions.
    sender: std::sync::Mutex<broadcast::Sender<Event>>,
    /// The last id handed out. Held across the commit so ids follow commit order.
    last_id: Mutex<u64>,
}

impl Default for EventBus {
    fn default() -> Self {
        EventBus {
            sender: std::sync::Mutex::new(broadcast::channel(CAPACITY).0),
            last_id: Mutex::new(0),
        }
    }
}

impl EventBus {
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.sender.lock().expect("event sender").subscribe()
    }

    /// Commits `tx`, then publishes `events` with the next ids.
    ///
    /// N.B. the id lock is taken *before* the commit: while this transaction holds the
    /// database's write lock no other writer can commit, and once it has committed the next
    /// writer of this server waits here until these events are out, so event order is commit
    /// order (of this server's commits: on SQLite there is one server; on PostgreSQL events
    /// reach every server through the database instead, see [`crate::relay`]).
    pub async fn commit(
        &self,
        tx: crate::store::WriteTx,
        events: Vec<EventBody>,
    ) -> Result<(), sqlx::Error> {
        if events.is_empty() {
            return tx.commit().await;
        }
        let mut last = self.last_id.lock().await;
        tx.commit().await?;
        self.send(&mut last, events);
        Ok(())
    }

    /// Publishes events committed elsewhere (relayed by [`crate::relay`]) with the next ids.
    pub async fn publish(&self, events: Vec<EventBody>) {
        let mut last = self.last_id.lock().await;
        self.send(&mut last, events);
    }

    fn send(&self, last: &mut u64, events: Vec<EventBody>) {
        let at = now_ms();
        let sender = self.sender.lock().expect("event sender");
        for body in events {
            *last += 1;
            // N.B. an error only means nobody is subscribed.
            let _ = sender.send(Event {
                id: *last,
                at,
                body,
            });
        }
    }

    /// Ends every current subscription (their streams close; new ones start afresh): for when
    /// events may have been missed, so clients reconnect and read the current state rather
    /// than go on from a stream with a hole in it.
    pub fn end_streams(&self) {
        *self.sender.lock().expect("event sender") = broadcast::channel(CAPACITY).0;
    }
}
