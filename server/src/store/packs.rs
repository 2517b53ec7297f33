//! Metric points as stored: packed, one row of `metric_packs` per lease, key and batch (issue 19,
//! migration `packed_metrics`). A point's own row cost PostgreSQL a heap tuple and a primary-key
//! entry, which bounded ingestion below 200k points/s on two cores; a batch of 500 points of one
//! key is now one row.
//!
//! A pack holds its points in ascending iteration order as text, `"iteration value;…"`, each
//! value written so that it parses back to the same `f64` (Rust's shortest round-trip `{:e}`;
//! the migration's SQL writes exact text too). Every reader unpacks through [`unpack`]; the
//! writers are [`insert_points`] and [`discard_redone`], which moves redone points out of their
//! packs into `discarded_metrics`. A leaf of the store: the fence, leases, evaluations and the
//! readers of series build on it.

use std::collections::{BTreeMap, HashSet};
use std::fmt::Write;

use sqlx::AnyConnection;

use super::{Engine, Store, StoreError, StoreResult};
use icod_api::lease::Point;

/// Packs written by one INSERT (5 bound parameters each, the lease's bound once per pack).
const PACKS_PER_STATEMENT: usize = 1000;

/// One stored point of a key: its iteration and value.
pub type Sample = (i64, f64);

/// The text of a pack of `samples`, which are in ascending iteration order.
pub fn pack(samples: &[Sample]) -> String {
    let mut text = String::with_capacity(samples.len() * 24);
    for (i, (iteration, value)) in samples.iter().enumerate() {
        if i > 0 {
            text.push(';');
        }
        // N.B. `{:e}` is the shortest text that parses back to the same value, and stays short
        // for large and tiny magnitudes, which `{}` writes out in full.
        write!(text, "{iteration} {value:e}").expect("writing to a String");
    }
    text
}

/// The samples of a pack's text; a pack that does not parse is a corrupt row.
pub fn unpack(text: &str) -> Result<Vec<Sample>, StoreError> {
    let corrupt = |part: &str| {
        StoreError::Corrupt(format!("metric pack: {part:?} is not \"iteration value\""))
    };
    if text.is_empty() {
        return Ok(Vec::new());
    }
    text.split(';')
        .map(|part| {
            let (iteration, value) = part.split_once(' ').ok_or_else(|| corrupt(part))?;
            Ok((
                iteration.parse().map_err(|_| corrupt(part))?,
                value.parse().map_err(|_| corrupt(part))?,
            ))
        })
        .collect()
}

/// A batch's points grouped by key, each key's in ascending iteration order; of two points with
/// one key and iteration the first is kept, as a resent point is not stored again.
fn by_key(points: &[Point]) -> BTreeMap<&str, Vec<Sample>> {
    let mut keys: BTreeMap<&str, BTreeMap<i64, f64>> = BTreeMap::new();
    for p in points {
        keys.entry(p.key.as_str())
            .or_default()
            .entry(p.iteration)
            .or_insert(p.value);
    }
    keys.into_iter()
        .map(|(key, samples)| (key, samples.into_iter().collect()))
        .collect()
}

/// Stores `points` under `lease_id`, each (lease, key, iteration) once: a point already stored
/// (a resent batch) is not stored again. Returns how many were new. The caller has fenced the
/// writer (a current lease, or the worker holding an evaluation, whose points are stored under
/// the training lease that wrote its candidate). A point's stage and attempt are its lease's.
///
/// N.B. the points already stored are found by reading the lease's packs that reach into the
/// batch's iterations (normally none: a batch continues where the last ended). Two writers of
/// one lease write different keys (the trainer its losses, an evaluation its split's scores at
/// its candidate's iteration), and a batch resent while the first is still being stored has the
/// same first iteration, which the primary key refuses once more.
pub(crate) async fn insert_points(
    conn: &mut AnyConnection,
    lease_id: &str,
    points: &[Point],
) -> StoreResult<usize> {
    let (Some(first), Some(last)) = (
        points.iter().map(|p| p.iteration).min(),
        points.iter().map(|p| p.iteration).max(),
    ) else {
        return Ok(0);
    };
    let mut batch = by_key(points);
    let reached: Vec<(String, String)> = sqlx::query_as(
        "SELECT key, points FROM metric_packs
         WHERE lease_id = $1 AND last_iteration >= $2 AND first_iteration <= $3",
    )
    .bind(lease_id)
    .bind(first)
    .bind(last)
    .fetch_all(&mut *conn)
    .await?;
    for (key, text) in reached {
        if let Some(samples) = batch.get_mut(key.as_str()) {
            let stored: HashSet<i64> = unpack(&text)?.into_iter().map(|(it, _)| it).collect();
            samples.retain(|(it, _)| !stored.contains(it));
        }
    }
    batch.retain(|_, samples| !samples.is_empty());
    let packs: Vec<(&str, Vec<Sample>)> = batch.into_iter().collect();
    let engine = Engine::of(conn);
    let mut stored = 0;
    for chunk in packs.chunks(PACKS_PER_STATEMENT) {
        let rows = engine.value_rows(1, chunk.len(), 5);
        // `RETURNING key`: a pack the primary key refused (the same batch stored meanwhile)
        // counts no point. `WHERE true` tells SQLite's parser the ON CONFLICT is the upsert's.
        let sql = format!(
            "INSERT INTO metric_packs (lease_id, key, first_iteration, last_iteration, points)
             SELECT v.column1, v.column2, v.column3, v.column4, v.column5
             FROM (VALUES {rows}) AS v WHERE true
             ON CONFLICT (lease_id, key, first_iteration) DO NOTHING
             RETURNING key"
        );
        let mut q = sqlx::query_as::<_, (String,)>(&sql);
        for (key, samples) in chunk {
            q = q
                .bind(lease_id)
                .bind(*key)
                .bind(samples[0].0)
                .bind(samples[samples.len() - 1].0)
                .bind(pack(samples));
        }
        let inserted: HashSet<String> = q
            .fetch_all(&mut *conn)
            .await?
            .into_iter()
            .map(|r| r.0)
            .collect();
        stored += chunk
            .iter()
            .filter(|(key, _)| inserted.contains(*key))
            .map(|(_, samples)| samples.len())
            .sum::<usize>();
    }
    // The count of points ever stored (`GET /metrics` sums it), exact on both engines.
    // Per lease, not one row for all: batches of different leases are stored at once on
    // PostgreSQL, and one counter row would make them queue for its lock.
    sqlx::query("UPDATE leases SET points_stored = points_stored + $2 WHERE id = $1")
        .bind(lease_id)
        .bind(stored as i64)
        .execute(&mut *conn)
        .await?;
    Ok(stored)
}

/// Moves the points earlier attempts of `stage_id` stored past `from` (all of them when the new
/// attempt starts afresh) out of the stage's series into `discarded_metrics`: that work is
/// being redone by `lease_id`, and its series must hold each iteration once. Returns how many
/// points moved.
pub(crate) async fn discard_redone(
    conn: &mut AnyConnection,
    stage_id: &str,
    lease_id: &str,
    from: Option<i64>,
) -> StoreResult<u64> {
    let past = from.unwrap_or(-1);
    // N.B. through the stage's leases: points are keyed by lease (see the migration
    // `metrics_per_lease`); their stage and attempt are the lease's. A pack reaching past
    // `from` keeps its points up to `from` and gives up the rest; discarded points are rare,
    // one row each, and keep no time of their own.
    let reaching: Vec<(String, i64, String, i64, String)> = sqlx::query_as(
        "SELECT p.lease_id, l.attempt, p.key, p.first_iteration, p.points
         FROM metric_packs p JOIN leases l ON l.id = p.lease_id
         WHERE l.stage_id = $1 AND p.last_iteration > $2 AND p.lease_id != $3",
    )
    .bind(stage_id)
    .bind(past)
    .bind(lease_id)
    .fetch_all(&mut *conn)
    .await?;
    let engine = Engine::of(conn);
    let mut moved = 0;
    for (lease, attempt, key, first, text) in reaching {
        let (kept, redone): (Vec<Sample>, Vec<Sample>) =
            unpack(&text)?.into_iter().partition(|(it, _)| *it <= past);
        match kept.last() {
            None => {
                sqlx::query(
                    "DELETE FROM metric_packs
                     WHERE lease_id = $1 AND key = $2 AND first_iteration = $3",
                )
                .bind(&lease)
                .bind(&key)
                .bind(first)
                .execute(&mut *conn)
                .await?;
            }
            Some(&(last, _)) => {
                sqlx::query(
                    "UPDATE metric_packs SET last_iteration = $4, points = $5
                     WHERE lease_id = $1 AND key = $2 AND first_iteration = $3",
                )
                .bind(&lease)
                .bind(&key)
                .bind(first)
                .bind(last)
                .bind(pack(&kept))
                .execute(&mut *conn)
                .await?;
            }
        }
        for chunk in redone.chunks(DISCARDED_PER_STATEMENT) {
            let sql = format!(
                "INSERT INTO discarded_metrics (stage_id, lease_id, attempt, iteration, key,
                                                value, discarded_by)
                 VALUES {}",
                engine.value_rows(1, chunk.len(), 7)
            );
            let mut q = sqlx::query(&sql);
            for (iteration, value) in chunk {
                q = q
                    .bind(stage_id)
                    .bind(&lease)
                    .bind(attempt)
                    .bind(*iteration)
                    .bind(&key)
                    .bind(*value)
                    .bind(lease_id);
            }
            q.execute(&mut *conn).await?;
        }
        moved += redone.len() as u64;
    }
    Ok(moved)
}

/// Discarded points written by one INSERT (7 bound parameters each).
const DISCARDED_PER_STATEMENT: usize = 1000;

/// A stored point with the attempt of the lease that stored it.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct StagePoint {
    pub attempt: i64,
    pub key: String,
    pub iteration: i64,
    pub value: f64,
}

/// `points` as one series per key, in iteration order and within an iteration by attempt: only
/// different leases (attempts) of a stage can share one.
pub(crate) fn series_by_key(mut points: Vec<StagePoint>) -> BTreeMap<String, Vec<Sample>> {
    points.sort_by(|a, b| (&a.key, a.iteration, a.attempt).cmp(&(&b.key, b.iteration, b.attempt)));
    let mut series: BTreeMap<String, Vec<Sample>> = BTreeMap::new();
    for p in points {
        series
            .entry(p.key)
            .or_default()
            .push((p.iteration, p.value));
    }
    series
}

impl Store {
    /// The points stored by `stage_id`'s leases (only `lease`'s, when given) under `keys` (all
    /// keys when empty), with their lease's attempt, in no particular order.
    pub(crate) async fn stage_points(
        &self,
        stage_id: &str,
        keys: &[String],
        lease: Option<&str>,
    ) -> StoreResult<Vec<StagePoint>> {
        let of_keys = if keys.is_empty() {
            String::new()
        } else {
            let marks: Vec<String> = (3..keys.len() + 3).map(|n| format!("${n}")).collect();
            format!(" AND p.key IN ({})", marks.join(", "))
        };
        // N.B. `$2` is the lease or NULL. Points are keyed by lease; their stage is found
        // through `leases_by_stage`.
        let sql = format!(
            "SELECT l.attempt, p.key, p.points FROM metric_packs p
             JOIN leases l ON l.id = p.lease_id
             WHERE l.stage_id = $1 AND ($2 IS NULL OR p.lease_id = $2){of_keys}"
        );
        let mut q = sqlx::query_as::<_, (i64, String, String)>(&sql)
            .bind(stage_id)
            .bind(lease);
        for key in keys {
            q = q.bind(key);
        }
        let mut out = Vec::new();
        for (attempt, key, text) in q.fetch_all(&self.pool).await? {
            for (iteration, value) in unpack(&text)? {
                out.push(StagePoint {
                    attempt,
                    key: key.clone(),
                    iteration,
                    value,
                });
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pack_parses_back_to_the_same_bits() {
        let samples: Vec<Sample> = vec![
            (0, 0.1 + 0.2),
            (1, -1e-300),
            (7, 1.7976931348623157e308),
            (8, 5e-324),
            (9, 0.0),
            (10, -0.0),
            (1 << 40, 1.0 / 3.0),
        ];
        let back = unpack(&pack(&samples)).unwrap();
        assert_eq!(back.len(), samples.len());
        for ((i, v), (j, w)) in samples.iter().zip(&back) {
            assert_eq!(i, j);
            assert_eq!(v.to_bits(), w.to_bits(), "{v} came back as {w}");
        }
        assert_eq!(unpack("").unwrap(), vec![]);
    }

    #[test]
    fn the_texts_postgresql_and_sqlite_write_parse_too() {
        // What the migration's SQL writes: PostgreSQL's float8 text, SQLite's quote().
        assert_eq!(
            unpack("3 0.30000000000000004;4 1e-300;5 1.0;6 1.00000000000000005551e-01;7 -Infinity")
                .unwrap(),
            vec![
                (3, 0.1 + 0.2),
                (4, 1e-300),
                (5, 1.0),
                (6, 0.1),
                (7, f64::NEG_INFINITY)
            ]
        );
    }

    #[test]
    fn a_pack_that_does_not_parse_is_a_corrupt_row_naming_the_part() {
        for text in ["1 0.5;2", "x 0.5", "1 half", "1 0.5;"] {
            match unpack(text) {
                Err(StoreError::Corrupt(message)) => {
                    assert!(message.contains("metric pack"), "{message}")
                }
                other => panic!("{text:?}: {other:?}"),
            }
        }
    }

    #[test]
    fn a_batch_is_grouped_by_key_in_iteration_order_keeping_the_first_of_a_repeat() {
        let p = |iteration, key: &str, value| Point {
            iteration,
            key: key.into(),
            value,
        };
        let batch = [
            p(3, "loss", 3.0),
            p(1, "loss", 1.0),
            p(2, "acc", 0.5),
            p(1, "loss", 9.0),
        ];
        let grouped = by_key(&batch);
        assert_eq!(grouped["loss"], vec![(1, 1.0), (3, 3.0)]);
        assert_eq!(grouped["acc"], vec![(2, 0.5)]);
        assert_eq!(grouped.len(), 2);
    }
}
