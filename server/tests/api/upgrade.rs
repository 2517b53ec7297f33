//! Upgrading a database keeps what it stored: the points of a SQLite database migrated up to
//! just before `metrics_per_lease` (issue 19) are all there after it and after `packed_metrics`,
//! under the same lease, key and iteration with the same bits, and each lease's count of stored
//! points is what it stored. `packed_metrics` keeps every value's bits on both engines (on
//! PostgreSQL when `ICOD_TEST_POSTGRES` is set).

use std::borrow::Cow;

use icod_server::store::packs::unpack;
use icod_server::store::{POSTGRES_MIGRATOR, SQLITE_MIGRATOR};
use sqlx::any::AnyPoolOptions;
use sqlx::migrate::Migrator;

/// The first migration after the one-row-per-point-with-an-id schema.
const METRICS_PER_LEASE: i64 = 20260114000000;

#[tokio::test]
async fn points_stored_before_metrics_per_lease_are_all_kept_packed_and_counted_per_lease() {
    sqlx::any::install_default_drivers();
    let dir = tempfile::tempdir().unwrap();
    let url = format!(
        "sqlite://{}?mode=rwc",
        dir.path().join("old.sqlite").display()
    );
    // N.B. one connection, so that turning foreign keys off holds for every statement: the
    // leases below belong to stages and workers this test does not make.
    let pool = AnyPoolOptions::new()
        .max_connections(1)
        .connect(&url)
        .await
        .unwrap();
    let before = Migrator {
        migrations: Cow::Owned(
            SQLITE_MIGRATOR
                .iter()
                .filter(|m| m.version < METRICS_PER_LEASE)
                .cloned()
                .collect(),
        ),
        ignore_missing: false,
        locking: true,
        no_tx: false,
    };
    before.run(&pool).await.unwrap();
    sqlx::query("PRAGMA foreign_keys = OFF")
        .execute(&pool)
        .await
        .unwrap();
    for (lease, attempt) in [("lease-a", 1), ("lease-b", 2), ("lease-c", 3)] {
        sqlx::query(
            "INSERT INTO leases (id, stage_id, worker_id, attempt, status, granted_at,
                                 expires_at)
             VALUES ($1, 'stage-1', 'worker-1', $2, 'expired', 0, 0)",
        )
        .bind(lease)
        .bind(attempt)
        .execute(&pool)
        .await
        .unwrap();
    }
    // lease-a stored 0..=5 of two keys and had 4 and 5 discarded by lease-b; lease-b stored
    // 4..=6 of `loss`; lease-c stored nothing.
    let mut kept = Vec::new();
    for it in 0..=5i64 {
        for key in ["loss", "val_unseen/sr"] {
            // Values whose shortest decimal text has 16 or 17 digits: a lossy packing shows.
            let value = it as f64 * 0.1 + key.len() as f64 / 3.0;
            let table = if it >= 4 {
                "discarded_metrics"
            } else {
                "metrics"
            };
            let extra = if it >= 4 { ", 'lease-b'" } else { "" };
            let column = if it >= 4 { ", discarded_by" } else { "" };
            sqlx::query(&format!(
                "INSERT INTO {table} (stage_id, lease_id, attempt, iteration, key, value,
                                      received_at{column})
                 VALUES ('stage-1', 'lease-a', 1, $1, $2, $3, 7{extra})"
            ))
            .bind(it)
            .bind(key)
            .bind(value)
            .execute(&pool)
            .await
            .unwrap();
            if it < 4 {
                kept.push(("lease-a".to_string(), key.to_string(), it, value));
            }
        }
    }
    for it in 4..=6i64 {
        let value = 100.0 + it as f64 / 7.0;
        sqlx::query(
            "INSERT INTO metrics (stage_id, lease_id, attempt, iteration, key, value,
                                  received_at)
             VALUES ('stage-1', 'lease-b', 2, $1, 'loss', $2, 8)",
        )
        .bind(it)
        .bind(value)
        .execute(&pool)
        .await
        .unwrap();
        kept.push(("lease-b".to_string(), "loss".to_string(), it, value));
    }

    SQLITE_MIGRATOR.run(&pool).await.unwrap();

    let (_, mut after) = stored_points(&pool).await;
    after.sort_by(|a, b| (&a.0, &a.1, a.2).cmp(&(&b.0, &b.1, b.2)));
    kept.sort_by(|a, b| (&a.0, &a.1, a.2).cmp(&(&b.0, &b.1, b.2)));
    assert_eq!(after, kept);
    let (discarded,): (i64,) = sqlx::query_as("SELECT COUNT(*) FROM discarded_metrics")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(discarded, 4);
    let counts: Vec<(String, i64)> =
        sqlx::query_as("SELECT id, points_stored FROM leases ORDER BY id")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert_eq!(
        counts,
        vec![
            ("lease-a".to_string(), 12),
            ("lease-b".to_string(), 3),
            ("lease-c".to_string(), 0),
        ]
    );
    // A pack of the same lease, key and first iteration again is refused by the new key, as a
    // resent batch's would be.
    let again = sqlx::query(
        "INSERT INTO metric_packs (lease_id, key, first_iteration, last_iteration, points)
         VALUES ('lease-b', 'loss', 4, 4, '4 1e0')",
    )
    .execute(&pool)
    .await;
    assert!(again.is_err(), "{again:?}");
}

/// The packs stored in `pool` and their points as (lease, key, iteration, value), each pack
/// checked to list its points by iteration from its first to its last.
async fn stored_points(pool: &sqlx::AnyPool) -> (usize, Vec<(String, String, i64, f64)>) {
    let packs: Vec<(String, String, i64, i64, String)> = sqlx::query_as(
        "SELECT lease_id, key, first_iteration, last_iteration, points FROM metric_packs",
    )
    .fetch_all(pool)
    .await
    .unwrap();
    let mut points = Vec::new();
    for (lease, key, first, last, text) in &packs {
        let samples = unpack(text).unwrap();
        assert_eq!(samples.first().map(|s| s.0), Some(*first), "{text}");
        assert_eq!(samples.last().map(|s| s.0), Some(*last), "{text}");
        assert!(samples.windows(2).all(|w| w[0].0 < w[1].0), "{text}");
        for (iteration, value) in samples {
            points.push((lease.clone(), key.clone(), iteration, value));
        }
    }
    (packs.len(), points)
}

/// The first migration that keeps points packed, a row per lease, key and batch.
const PACKED_METRICS: i64 = 20260117000000;

/// Migrates `pool` to just before `packed_metrics`, stores one-row points whose values need
/// every digit of their text, migrates to the end and checks every point is in a pack with the
/// same bits.
async fn points_come_through_packing_bit_for_bit(pool: &sqlx::AnyPool, migrator: &Migrator) {
    let before = Migrator {
        migrations: Cow::Owned(
            migrator
                .iter()
                .filter(|m| m.version < PACKED_METRICS)
                .cloned()
                .collect(),
        ),
        ignore_missing: false,
        locking: true,
        no_tx: false,
    };
    before.run(pool).await.unwrap();
    let values: [f64; 8] = [
        0.1 + 0.2,
        1.0 / 3.0,
        -1e-300,
        5e-324,
        1.7976931348623157e308,
        0.0,
        12345.0,
        -2.5e-7,
    ];
    let mut kept = Vec::new();
    // Stored out of order: a pack lists its points by iteration.
    for (i, value) in values.iter().enumerate().rev() {
        for (lease, key) in [
            ("lease-a", "loss"),
            ("lease-a", "B/val_unseen/sr"),
            ("lease-b", "loss"),
        ] {
            let iteration = (i as i64) * 1000 + key.len() as i64;
            sqlx::query(
                "INSERT INTO metrics (lease_id, key, iteration, value) VALUES ($1, $2, $3, $4)",
            )
            .bind(lease)
            .bind(key)
            .bind(iteration)
            .bind(*value)
            .execute(pool)
            .await
            .unwrap();
            kept.push((
                lease.to_string(),
                key.to_string(),
                iteration,
                value.to_bits(),
            ));
        }
    }
    migrator.run(pool).await.unwrap();
    let (packs, points) = stored_points(pool).await;
    assert_eq!(packs, 3, "a pack per lease and key");
    let mut after: Vec<_> = points
        .into_iter()
        .map(|(lease, key, iteration, value)| (lease, key, iteration, value.to_bits()))
        .collect();
    after.sort();
    kept.sort();
    assert_eq!(after, kept);
}

#[tokio::test]
async fn sqlite_packs_the_points_it_stored_bit_for_bit() {
    sqlx::any::install_default_drivers();
    let dir = tempfile::tempdir().unwrap();
    let url = format!(
        "sqlite://{}?mode=rwc",
        dir.path().join("old.sqlite").display()
    );
    let pool = AnyPoolOptions::new().connect(&url).await.unwrap();
    points_come_through_packing_bit_for_bit(&pool, &SQLITE_MIGRATOR).await;
}

#[tokio::test]
async fn postgresql_packs_the_points_it_stored_bit_for_bit() {
    if !crate::helpers::postgres_or_skip() {
        return;
    }
    sqlx::any::install_default_drivers();
    let dir = tempfile::tempdir().unwrap();
    let url = crate::helpers::postgres_database_url(dir.path());
    crate::helpers::create_test_database(&url).await;
    let pool = AnyPoolOptions::new().connect(&url).await.unwrap();
    points_come_through_packing_bit_for_bit(&pool, &POSTGRES_MIGRATOR).await;
}
