//! The two engines' migrations (`migrations/sqlite`, `migrations/postgres`) build the same
//! tables, columns and named indexes: the store's statements are written once for both, so a
//! change made to one folder only must fail here. Runs when `ICOD_TEST_POSTGRES` is set.

use std::collections::BTreeSet;

use crate::helpers::*;

#[tokio::test]
async fn both_engines_migrate_to_the_same_tables_columns_and_indexes() {
    if !postgres_or_skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let sqlite = icod_server::store::Store::open(&format!(
        "sqlite://{}",
        dir.path().join("schema.sqlite").display()
    ))
    .await
    .unwrap();
    let url = postgres_database_url(dir.path());
    create_test_database(&url).await;
    let postgres = icod_server::store::Store::open(&url).await.unwrap();

    let columns = |rows: Vec<(String, String)>| -> BTreeSet<(String, String)> {
        rows.into_iter()
            .filter(|(t, _)| t != "_sqlx_migrations")
            .collect()
    };
    let on_sqlite = columns(
        sqlx::query_as(
            "SELECT m.name, p.name FROM sqlite_master m, pragma_table_info(m.name) p
             WHERE m.type = 'table' AND m.name NOT LIKE 'sqlite_%'",
        )
        .fetch_all(&sqlite.pool)
        .await
        .unwrap(),
    );
    let on_postgres = columns(
        sqlx::query_as(
            "SELECT CAST(table_name AS TEXT), CAST(column_name AS TEXT)
             FROM information_schema.columns WHERE table_schema = 'public'",
        )
        .fetch_all(&postgres.pool)
        .await
        .unwrap(),
    );
    assert!(on_sqlite.len() > 60, "{on_sqlite:?}");
    assert_eq!(on_sqlite, on_postgres);

    let indexes = |rows: Vec<(String,)>| -> BTreeSet<String> {
        rows.into_iter()
            .map(|r| r.0)
            .filter(|n| !n.starts_with("sqlite_autoindex") && !n.ends_with("_pkey"))
            .filter(|n| !n.contains("_sqlx_migrations") && !n.ends_with("_key"))
            .collect()
    };
    let on_sqlite = indexes(
        sqlx::query_as("SELECT name FROM sqlite_master WHERE type = 'index'")
            .fetch_all(&sqlite.pool)
            .await
            .unwrap(),
    );
    let on_postgres = indexes(
        sqlx::query_as(
            "SELECT CAST(indexname AS TEXT) FROM pg_indexes WHERE schemaname = 'public'",
        )
        .fetch_all(&postgres.pool)
        .await
        .unwrap(),
    );
    assert!(
        on_sqlite.contains("one_active_lease_per_stage"),
        "{on_sqlite:?}"
    );
    assert_eq!(on_sqlite, on_postgres);
}

/// A pooled connection that the database closed while it sat idle (a restart, an
/// administrator, an idle timeout) is found out and replaced before a request uses it: the
/// pool checks connections idle for `IDLE_BEFORE_PING` or longer, not each one on every use.
#[tokio::test]
async fn a_connection_the_database_closed_while_idle_is_replaced_before_use() {
    if !postgres_or_skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let url = postgres_database_url(dir.path());
    create_test_database(&url).await;
    let store = icod_server::store::Store::open(&url).await.unwrap();
    store.workers().await.unwrap();
    let admin = sqlx::AnyPool::connect(&test_postgres().unwrap())
        .await
        .unwrap();
    let name = url.rsplit_once('/').unwrap().1;
    let (closed,): (i64,) = sqlx::query_as(
        "SELECT COUNT(*) FROM (SELECT pg_terminate_backend(pid) FROM pg_stat_activity
                               WHERE datname = $1) t",
    )
    .bind(name)
    .fetch_one(&admin)
    .await
    .unwrap();
    assert!(closed >= 1, "the store's pool had no connection open");
    tokio::time::sleep(
        icod_server::store::IDLE_BEFORE_PING + std::time::Duration::from_millis(200),
    )
    .await;
    for _ in 0..3 {
        store.workers().await.expect("a closed connection was used");
    }
}
