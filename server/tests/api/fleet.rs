//! Two servers on one PostgreSQL database (issue 19): the claim and the lease sweep stay
//! exactly-once across them. Runs whenever `ICOD_TEST_POSTGRES` names a server, whatever the
//! suite's engine (two servers do not share a SQLite file, and are not meant to). Each server
//! has its own runtime, pool, sweeper and wake-ups: they share nothing but the database.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::helpers::*;

const CHAINS: usize = 80;
const CLAIMERS: usize = 50;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_servers_on_one_database_grant_every_stage_once_and_sweep_each_expiry_once() {
    if !postgres_or_skip() {
        return;
    }
    // N.B. leases long enough to outlast the claiming, short enough to expire in the test.
    let lease = Duration::from_secs(8);
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let database = postgres_database_url(dir.path());
    let a = Arc::new(
        spawn_app_with(dir, |c| {
            c.lease_duration = lease;
            c.database_url = Some(database);
        })
        .await,
    );
    let database = a.database_url.clone();
    let b = Arc::new(
        spawn_app_with(Arc::new(tempfile::tempdir().unwrap()), move |c| {
            c.lease_duration = lease;
            c.database_url = Some(database);
        })
        .await,
    );
    assert_eq!(a.database_url, b.database_url);

    let mut stages = BTreeSet::new();
    for i in 0..CHAINS {
        let mut s = spec(&format!("fleet-{i}"), &["L"]);
        // Distinct data: no stage is another's cache twin, so all are ready at once.
        s["dataset"]["synthetic"]["seed"] = json!(i + 1);
        let submitted_to = if i % 2 == 0 { &a } else { &b };
        let chain = submitted_to.submit(s).await;
        for stage in chain["stages"].as_array().unwrap() {
            stages.insert(stage["id"].as_str().unwrap().to_string());
        }
    }
    assert_eq!(stages.len(), CHAINS, "one stage per chain");

    // Half the claimers poll one server, half the other; each takes stages until a poll
    // comes back empty.
    let token = a.token("worker").await;
    let mut claimers = Vec::new();
    for i in 0..CLAIMERS {
        let app = if i % 2 == 0 { a.clone() } else { b.clone() };
        let worker = app.register(&token, &format!("claimer-{i}")).await;
        let token = token.clone();
        claimers.push(tokio::spawn(async move {
            let mut got = Vec::new();
            while let Some(grant) = app.lease(&token, &worker, 1).await {
                got.push(grant);
            }
            got
        }));
    }
    let mut granted: BTreeMap<String, Vec<Value>> = BTreeMap::new();
    for c in claimers {
        for grant in c.await.unwrap() {
            let stage = grant["stage_id"].as_str().unwrap().to_string();
            granted.entry(stage).or_default().push(grant);
        }
    }
    let twice: Vec<_> = granted.iter().filter(|(_, g)| g.len() > 1).collect();
    assert!(twice.is_empty(), "granted more than once: {twice:?}");
    assert_eq!(
        granted.keys().cloned().collect::<BTreeSet<_>>(),
        stages,
        "every stage granted"
    );
    assert!(granted.values().all(|g| g[0]["attempt"] == 1));

    // Nobody heartbeats: both sweepers see every lease expire; each is ended and its stage
    // requeued once.
    let pool = a.database().await;
    let deadline = Instant::now() + lease + Duration::from_secs(30);
    loop {
        let (queued,): (i64,) =
            sqlx::query_as("SELECT COUNT(*) FROM stages WHERE status = 'queued'")
                .fetch_one(&pool)
                .await
                .unwrap();
        if queued == CHAINS as i64 {
            break;
        }
        assert!(Instant::now() < deadline, "{queued} of {CHAINS} requeued");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let leases: Vec<(String, String, i64)> =
        sqlx::query_as("SELECT stage_id, status, attempt FROM leases ORDER BY stage_id")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert_eq!(leases.len(), CHAINS, "one lease per stage: {leases:?}");
    assert!(
        leases.iter().all(|(_, s, n)| s == "expired" && *n == 1),
        "{leases:?}"
    );
    let requeues: Vec<(String, i64)> =
        sqlx::query_as("SELECT last_error, attempt FROM stages ORDER BY id")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert!(
        requeues
            .iter()
            .all(|(e, n)| e.ends_with("expired; requeued") && *n == 1),
        "{requeues:?}"
    );
    // Both servers' /metrics read the one database.
    for app in [&a, &b] {
        let text = app
            .client
            .get(app.url("/metrics"))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        assert!(
            text.lines()
                .any(|l| l == format!("icod_lease_expiries_total {CHAINS}")),
            "{text}"
        );
    }
    pool.close().await;
}

/// A commit on one server reaches every server on the database (`icod_server::relay`): the
/// other's lease waiters are woken, and each server's event subscribers get its events once,
/// the committing server's own included.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_submission_through_one_server_is_an_event_on_every_server_and_wakes_their_waiters() {
    if !postgres_or_skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let url = postgres_database_url(dir.path());
    create_test_database(&url).await;
    let here = icod_server::store::Store::open(&url).await.unwrap();
    let there = icod_server::store::Store::open(&url).await.unwrap();
    let stop = tokio_util::sync::CancellationToken::new();
    for store in [&here, &there] {
        let relay = icod_server::relay::Relay::connect(&url).await.unwrap();
        tokio::spawn(relay.run(store.clone(), stop.clone()));
    }
    let mut heard_here = here.events.subscribe();
    let mut heard_there = there.events.subscribe();
    let notified = there.ready.notified();
    tokio::pin!(notified);
    notified.as_mut().enable();

    let spec: icod_api::spec::ChainSpec = serde_json::from_value(spec("heard", &["L"])).unwrap();
    let chain_id = here.create_chain(&spec, 3).await.unwrap();
    tokio::time::timeout(Duration::from_secs(10), notified)
        .await
        .expect("the other store's waiters were woken");
    // A second commit, through the other server.
    there.pause_chain(&chain_id).await.unwrap();
    let chain = |status| icod_server::events::EventBody::Chain {
        chain_id: chain_id.clone(),
        status,
    };
    use icod_api::status::ChainStatus;
    for (name, heard) in [("here", &mut heard_here), ("there", &mut heard_there)] {
        let first = next_event(heard, name).await;
        let second = next_event(heard, name).await;
        assert_eq!(first.body, chain(ChainStatus::Queued), "{name}");
        assert_eq!(second.body, chain(ChainStatus::Paused), "{name}");
        assert_eq!(second.id, first.id + 1, "{name}: ids follow commit order");
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    for (name, heard) in [("here", &mut heard_here), ("there", &mut heard_there)] {
        assert!(heard.try_recv().is_err(), "{name} heard an event twice");
    }
    stop.cancel();
}

async fn next_event(
    heard: &mut tokio::sync::broadcast::Receiver<icod_server::events::Event>,
    name: &str,
) -> icod_server::events::Event {
    tokio::time::timeout(Duration::from_secs(10), heard.recv())
        .await
        .unwrap_or_else(|_| panic!("{name} heard too few events"))
        .unwrap()
}
