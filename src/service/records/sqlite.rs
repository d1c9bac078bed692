//! The records in SQLite (`DIR/hairbake.db`, write-ahead log, every commit synced): the default,
//! one server alone on its `--data` (`service::DataLock`). Statements are short indexed reads and
//! writes on one connection behind a std `Mutex`, far shorter than a trip to a blocking pool;
//! every write that reads first runs in an immediate transaction, so the check and the change
//! are one step.
//!
//! Schema versions are `PRAGMA user_version`, applied at open from `migrations/sqlite/` in one
//! immediate transaction (a second process opening at once waits for it, then finds them done).

use super::*;
use rusqlite::{Connection, OptionalExtension, Transaction, TransactionBehavior, params};
use std::path::Path;
use std::sync::Arc;

/// The versioned migrations, in order: (version, file's text).
const MIGRATIONS: [(u32, &str); 5] = [
    (1, include_str!("migrations/sqlite/0001_records.sql")),
    (2, include_str!("migrations/sqlite/0002_leases.sql")),
    (3, include_str!("migrations/sqlite/0003_claim_index.sql")),
    (4, include_str!("migrations/sqlite/0004_jobs_order.sql")),
    (5, include_str!("migrations/sqlite/0005_bakes_order.sql")),
];

/// Columns that databases made before versioned migrations may lack (added before migration 1).
const LEGACY_COLUMNS: [(&str, &str, &str); 3] = [
    ("bakes", "plan", "plan TEXT"),
    ("bakes", "crashes", "crashes INTEGER NOT NULL DEFAULT 0"),
    ("idempotency", "created", "created INTEGER NOT NULL DEFAULT 0"),
];

pub struct Sqlite {
    db: Mutex<Connection>,
    changes: Arc<Changes>,
}

fn job_row(r: &rusqlite::Row) -> rusqlite::Result<Job> {
    Ok(Job { id: r.get(0)?, bake: r.get(1)?, priority: r.get(2)?, format: r.get(3)?, width: r.get(4)?, height: r.get(5)? })
}

fn record_row(r: &rusqlite::Row) -> rusqlite::Result<Record> {
    Ok(Record {
        id: r.get(0)?,
        request: r.get(1)?,
        state: State::parse(&r.get::<_, String>(2)?),
        error: r.get(3)?,
        seconds: r.get(4)?,
        plan: r.get(5)?,
        done: r.get::<_, i64>(6)?.max(0) as u64,
        total: r.get::<_, i64>(7)?.max(0) as u64,
        attempt: r.get(8)?,
        created: r.get(9)?,
    })
}

const RECORD: &str = "SELECT id, request, state, error, seconds, plan, done, total, attempt, created FROM bakes WHERE id = ?1";

/// Applies the migrations `db` has not had, under the write lock.
fn migrate(db: &mut Connection) -> Result<(), StoreError> {
    let tx = db.transaction_with_behavior(TransactionBehavior::Immediate)?;
    let version: u32 = tx.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    let latest = MIGRATIONS[MIGRATIONS.len() - 1].0;
    if version > latest {
        return Err(StoreError::open(
            "opening the database",
            std::io::Error::other(format!("its schema is version {version}, made by a newer hairbake; this one knows up to {latest}")),
        ));
    }
    for (v, sql) in MIGRATIONS {
        if v <= version {
            continue;
        }
        if v == 1 {
            for (table, column, declaration) in LEGACY_COLUMNS {
                let table_exists: bool = tx.prepare("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?1")?.exists([table])?;
                let has: bool = tx.prepare(&format!("SELECT 1 FROM pragma_table_info('{table}') WHERE name = ?1"))?.exists([column])?;
                if table_exists && !has {
                    tx.execute_batch(&format!("ALTER TABLE {table} ADD COLUMN {declaration}"))?;
                }
            }
        }
        tx.execute_batch(sql).map_err(|e| StoreError::open(format!("applying migration {v}"), e))?;
        tx.pragma_update(None, "user_version", v)?;
    }
    tx.commit()?;
    Ok(())
}

impl Sqlite {
    /// Opens (creating if needed) the database at `path`, bringing its schema up to date.
    pub fn open(path: &Path, changes: Arc<Changes>) -> Result<Sqlite, StoreError> {
        let mut db = Connection::open(path).map_err(|e| StoreError::open("opening the database", e))?;
        db.execute_batch("PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL;").map_err(|e| StoreError::open("preparing the database", e))?;
        db.busy_timeout(std::time::Duration::from_secs(10)).map_err(|e| StoreError::open("preparing the database", e))?;
        migrate(&mut db)?;
        Ok(Sqlite { db: Mutex::new(db), changes })
    }

    fn db(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.db.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Runs `sql` as is (tests that set up states no API call makes quickly).
    #[cfg(test)]
    pub(crate) fn execute(&self, sql: &str) {
        self.db().execute_batch(sql).unwrap();
    }

    fn write<T>(&self, f: impl FnOnce(&Transaction) -> Result<T, StoreError>) -> Result<T, StoreError> {
        let mut db = self.db();
        let tx = db.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let out = f(&tx)?;
        tx.commit()?;
        Ok(out)
    }
}

/// `Records::reap` inside a transaction; true if anything changed.
fn reap_in(tx: &Transaction, now: i64) -> Result<bool, StoreError> {
    let max = MAX_CRASHES as i64;
    let bakes = tx.execute(
        "UPDATE bakes SET
             state = CASE WHEN cancel = 1 THEN 'canceled' WHEN crashes + 1 >= ?2 THEN 'failed' ELSE 'queued' END,
             error = CASE WHEN cancel = 1 THEN NULL WHEN crashes + 1 >= ?2 THEN ?3 ELSE NULL END,
             crashes = crashes + 1, owner = NULL, lease_until = NULL, cancel = 0
         WHERE state = 'running' AND (lease_until IS NULL OR lease_until < ?1)",
        params![now, max, crashed_bake_error()],
    )?;
    let frames = tx.execute(
        "UPDATE job_frames SET
             state = CASE WHEN crashes + 1 >= ?2 THEN 'failed' ELSE 'pending' END,
             error = CASE WHEN crashes + 1 >= ?2 THEN ?3 ELSE NULL END,
             crashes = crashes + 1, owner = NULL, lease_until = NULL
         WHERE state = 'running' AND (lease_until IS NULL OR lease_until < ?1)",
        params![now, max, crashed_frame_error()],
    )?;
    Ok(bakes + frames > 0)
}

fn queued_in(tx: &Connection) -> Result<u64, StoreError> {
    Ok(tx.query_row("SELECT COUNT(*) FROM bakes WHERE state = 'queued'", [], |r| r.get::<_, i64>(0))? as u64)
}

impl Records for Sqlite {
    fn kind(&self) -> &'static str {
        "sqlite"
    }

    fn poll_interval(&self) -> std::time::Duration {
        std::time::Duration::from_secs(5)
    }

    fn get(&self, id: &str) -> Result<Option<Record>, StoreError> {
        Ok(self.db().query_row(RECORD, params![id], record_row).optional()?)
    }

    fn submit(&self, id: &str, request: &str, capacity: u64) -> Result<(Record, Submitted), StoreError> {
        let (record, submitted) = self.write(|tx| {
            let state: Option<State> = tx.query_row("SELECT state FROM bakes WHERE id = ?1", params![id], |r| Ok(State::parse(&r.get::<_, String>(0)?))).optional()?;
            let submitted = match state {
                None | Some(State::Failed | State::Canceled) if queued_in(tx)? >= capacity => Submitted::Full,
                None => {
                    tx.execute("INSERT INTO bakes (id, request, state, created) VALUES (?1, ?2, 'queued', ?3)", params![id, request, now_nanos()])?;
                    Submitted::Inserted
                }
                Some(State::Failed | State::Canceled) => {
                    tx.execute("UPDATE bakes SET state = 'queued', error = NULL, seconds = NULL, crashes = 0, cancel = 0 WHERE id = ?1", params![id])?;
                    Submitted::Requeued
                }
                Some(State::Running) => {
                    tx.execute("UPDATE bakes SET cancel = 0 WHERE id = ?1", params![id])?;
                    Submitted::Existing
                }
                Some(_) => Submitted::Existing,
            };
            let record = tx.query_row(RECORD, params![id], record_row).optional()?;
            Ok((record, submitted))
        })?;
        if submitted != Submitted::Full {
            self.changes.bump();
        }
        match record {
            Some(r) => Ok((r, submitted)),
            // Full for a bake never recorded: what it would have been.
            None => Ok((Record::queued(id, request), submitted)),
        }
    }

    fn queued(&self) -> Result<u64, StoreError> {
        queued_in(&self.db())
    }

    fn cancel(&self, id: &str) -> Result<Option<Cancel>, StoreError> {
        let out = self.write(|tx| {
            let state: Option<State> = tx.query_row("SELECT state FROM bakes WHERE id = ?1", params![id], |r| Ok(State::parse(&r.get::<_, String>(0)?))).optional()?;
            Ok(match state {
                None => None,
                Some(State::Queued | State::Canceled) => {
                    tx.execute("UPDATE bakes SET state = 'canceled' WHERE id = ?1", params![id])?;
                    Some(Cancel::Canceled)
                }
                Some(State::Running) => {
                    tx.execute("UPDATE bakes SET cancel = 1 WHERE id = ?1", params![id])?;
                    Some(Cancel::Stopping)
                }
                Some(s) => Some(Cancel::Ended(s)),
            })
        })?;
        self.changes.bump();
        Ok(out)
    }

    fn recompute(&self, id: &str) -> Result<bool, StoreError> {
        let n = self.db().execute("UPDATE bakes SET state = 'queued', error = NULL, crashes = 0 WHERE id = ?1 AND state = 'succeeded'", params![id])?;
        if n == 1 {
            self.changes.unsettle();
            self.changes.bump();
        }
        Ok(n == 1)
    }

    fn set_plan(&self, id: &str, plan: &str) -> Result<(), StoreError> {
        self.db().execute("UPDATE bakes SET plan = ?2 WHERE id = ?1", params![id, plan])?;
        Ok(())
    }

    fn claim_bake(&self, owner: &str, now: i64, lease_until: i64) -> Result<Option<BakeClaim>, StoreError> {
        let (claim, reaped) = self.write(|tx| {
            let reaped = reap_in(tx, now)?;
            let next: Option<(String, String)> = tx
                .query_row("SELECT id, request FROM bakes WHERE state = 'queued' ORDER BY created, id LIMIT 1", [], |r| Ok((r.get(0)?, r.get(1)?)))
                .optional()?;
            let Some((id, request)) = next else { return Ok((None, reaped)) };
            let attempt: i64 = tx.query_row(
                "UPDATE bakes SET state = 'running', attempt = attempt + 1, owner = ?2, lease_until = ?3, cancel = 0, done = 0, total = 0, error = NULL
                 WHERE id = ?1 RETURNING attempt",
                params![id, owner, lease_until],
                |r| r.get(0),
            )?;
            Ok((Some(BakeClaim { id, request, attempt }), reaped))
        })?;
        if claim.is_some() || reaped {
            self.changes.bump();
        }
        Ok(claim)
    }

    fn renew_bake(&self, claim: &BakeClaim, lease_until: i64, done: u64, total: u64) -> Result<Renewal, StoreError> {
        let cancel: Option<bool> = self
            .db()
            .query_row(
                "UPDATE bakes SET lease_until = ?3, done = ?4, total = ?5 WHERE id = ?1 AND attempt = ?2 AND state = 'running' RETURNING cancel",
                params![claim.id, claim.attempt, lease_until, done as i64, total as i64],
                |r| r.get(0),
            )
            .optional()?;
        Ok(cancel.map_or(Renewal::Lost, |cancel| Renewal::Held { cancel }))
    }

    fn finish_bake(&self, claim: &BakeClaim, outcome: &BakeOutcome) -> Result<Option<State>, StoreError> {
        let (state, error, seconds, crashes) = outcome.columns("CASE WHEN cancel = 1 THEN 'canceled' ELSE 'queued' END");
        let stored: Option<String> = self
            .db()
            .query_row(
                &format!(
                    "UPDATE bakes SET state = {state}, error = ?3,
                         seconds = CASE WHEN {state} = 'queued' THEN NULL ELSE ?4 END,
                         crashes = {crashes}, owner = NULL, lease_until = NULL, cancel = 0
                     WHERE id = ?1 AND attempt = ?2 AND state = 'running' RETURNING state"
                ),
                params![claim.id, claim.attempt, error, seconds],
                |r| r.get(0),
            )
            .optional()?;
        let stored = stored.map(|s| State::parse(&s));
        if stored.is_some_and(|s| s != State::Succeeded) {
            self.changes.unsettle();
        }
        self.changes.bump();
        Ok(stored)
    }

    fn insert_job(&self, job: &Job, frames: std::ops::RangeInclusive<u32>) -> Result<bool, StoreError> {
        let new = self.write(|tx| {
            let n = tx.execute(
                "INSERT INTO jobs (id, bake, priority, format, width, height, created) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7) ON CONFLICT DO NOTHING",
                params![job.id, job.bake, job.priority, job.format, job.width, job.height, now_nanos()],
            )?;
            if n == 1 {
                let mut insert = tx.prepare("INSERT INTO job_frames (job, frame, state) VALUES (?1, ?2, 'pending')")?;
                for f in frames {
                    insert.execute(params![job.id, f])?;
                }
            } else {
                // Posted again: a retry. Its priority is the new one, and frames that failed (its
                // bake was canceled or failed, and has been queued again) render again.
                tx.execute("UPDATE jobs SET priority = ?2 WHERE id = ?1", params![job.id, job.priority])?;
                tx.execute("UPDATE job_frames SET state = 'pending', error = NULL, crashes = 0 WHERE job = ?1 AND state = 'failed'", params![job.id])?;
            }
            Ok(n == 1)
        })?;
        self.changes.bump();
        Ok(new)
    }

    fn job(&self, id: &str) -> Result<Option<Job>, StoreError> {
        Ok(self.db().query_row("SELECT id, bake, priority, format, width, height FROM jobs WHERE id = ?1", params![id], job_row).optional()?)
    }

    fn job_frames(&self, id: &str) -> Result<Vec<(u32, FrameState, Option<String>)>, StoreError> {
        let db = self.db();
        let mut stmt = db.prepare("SELECT frame, state, error FROM job_frames WHERE job = ?1 ORDER BY frame")?;
        let rows = stmt.query_map(params![id], |r| Ok((r.get(0)?, FrameState::parse(&r.get::<_, String>(1)?), r.get(2)?)))?;
        Ok(rows.collect::<Result<Vec<_>, _>>()?)
    }

    fn bakes_page(&self, state: Option<State>, before: Option<&str>, limit: u32) -> Result<Vec<Record>, StoreError> {
        let db = self.db();
        // A cursor names its place; a bake id is looked up.
        let (created, id): (i64, String) = match before.map(|b| (b, super::parse_cursor(b))) {
            Some((_, Some(key))) => key,
            Some((b, None)) => db
                .query_row("SELECT created, id FROM bakes WHERE id = ?1", params![b], |r| Ok((r.get(0)?, r.get(1)?)))
                .optional()?
                .ok_or_else(|| StoreError::UnknownBake(b.to_string()))?,
            None => (i64::MAX, String::new()),
        };
        let columns = "SELECT id, request, state, error, seconds, plan, done, total, attempt, created FROM bakes";
        // Row values, so that the index on (created, id) is walked as a range.
        let keyset = "(created, id) < (?1, ?2)";
        let rows = match state {
            Some(st) => {
                let mut stmt = db.prepare(&format!("{columns} WHERE state = ?4 AND {keyset} ORDER BY created DESC, id DESC LIMIT ?3"))?;
                stmt.query_map(params![created, id, limit, st.as_str()], record_row)?.collect::<Result<Vec<_>, _>>()?
            }
            None => {
                let mut stmt = db.prepare(&format!("{columns} WHERE {keyset} ORDER BY created DESC, id DESC LIMIT ?3"))?;
                stmt.query_map(params![created, id, limit], record_row)?.collect::<Result<Vec<_>, _>>()?
            }
        };
        Ok(rows)
    }

    fn jobs_page(&self, after: Option<&str>, limit: u32) -> Result<Vec<Job>, StoreError> {
        let db = self.db();
        let (created, id): (i64, String) = match after {
            Some(a) => db
                .query_row("SELECT created, id FROM jobs WHERE id = ?1", params![a], |r| Ok((r.get(0)?, r.get(1)?)))
                .optional()?
                .ok_or_else(|| StoreError::UnknownJob(a.to_string()))?,
            None => (i64::MIN, String::new()),
        };
        let mut stmt = db.prepare(
            "SELECT id, bake, priority, format, width, height FROM jobs WHERE created > ?1 OR (created = ?1 AND id > ?2) ORDER BY created, id LIMIT ?3",
        )?;
        let rows = stmt.query_map(params![created, id, limit], job_row)?;
        Ok(rows.collect::<Result<Vec<_>, _>>()?)
    }

    fn claim_frame(&self, owner: &str, now: i64, lease_until: i64) -> Result<Option<FrameClaim>, StoreError> {
        let (claim, changed) = self.write(|tx| {
            let mut changed = reap_in(tx, now)?;
            changed |= tx.execute(
                "UPDATE job_frames SET state = 'failed', error = 'the bake did not succeed'
                 WHERE state = 'pending' AND job IN
                   (SELECT j.id FROM jobs j JOIN bakes b ON b.id = j.bake WHERE b.state IN ('failed', 'canceled'))",
                [],
            )? > 0;
            // The first job in priority order whose bake succeeded and that has a pending frame,
            // then its first pending frame: both through indexes, so a claim costs the jobs it
            // walks past, not the frames queued. The jobs are walked in their claim index's
            // order and the bake looked up per job (a join would start from the bake and sort
            // all its jobs: 1.2 ms at 1,000 jobs against 0.01).
            let next = tx
                .query_row(
                    "SELECT j.id, j.bake, j.priority, j.format, j.width, j.height,
                            (SELECT MIN(f.frame) FROM job_frames f WHERE f.job = j.id AND f.state = 'pending')
                     FROM jobs j
                     WHERE (SELECT b.state FROM bakes b WHERE b.id = j.bake) = 'succeeded'
                       AND EXISTS (SELECT 1 FROM job_frames f WHERE f.job = j.id AND f.state = 'pending')
                     ORDER BY j.priority DESC, j.created, j.id LIMIT 1",
                    [],
                    |r| Ok((job_row(r)?, r.get::<_, u32>(6)?)),
                )
                .optional()?;
            let Some((job, frame)) = next else { return Ok((None, changed)) };
            let attempt: i64 = tx.query_row(
                "UPDATE job_frames SET state = 'running', attempt = attempt + 1, owner = ?3, lease_until = ?4, error = NULL
                 WHERE job = ?1 AND frame = ?2 RETURNING attempt",
                params![job.id, frame, owner, lease_until],
                |r| r.get(0),
            )?;
            Ok((Some(FrameClaim { job, frame, attempt }), true))
        })?;
        if changed {
            self.changes.bump();
        }
        Ok(claim)
    }

    fn finish_frame(&self, claim: &FrameClaim, state: FrameState, error: Option<&str>) -> Result<bool, StoreError> {
        let n = self.db().execute(
            "UPDATE job_frames SET state = ?4, error = ?5, crashes = 0, owner = NULL, lease_until = NULL
             WHERE job = ?1 AND frame = ?2 AND attempt = ?3 AND state = 'running'",
            params![claim.job.id, claim.frame, claim.attempt, state.as_str(), error],
        )?;
        self.changes.bump();
        Ok(n == 1)
    }

    fn renew_frame(&self, claim: &FrameClaim, lease_until: i64) -> Result<bool, StoreError> {
        let n = self.db().execute(
            "UPDATE job_frames SET lease_until = ?4 WHERE job = ?1 AND frame = ?2 AND attempt = ?3 AND state = 'running'",
            params![claim.job.id, claim.frame, claim.attempt, lease_until],
        )?;
        Ok(n == 1)
    }

    fn release(&self, owner: &str) -> Result<(), StoreError> {
        self.write(|tx| {
            tx.execute(
                "UPDATE bakes SET state = CASE WHEN cancel = 1 THEN 'canceled' ELSE 'queued' END, owner = NULL, lease_until = NULL, cancel = 0
                 WHERE owner = ?1 AND state = 'running'",
                params![owner],
            )?;
            tx.execute("UPDATE job_frames SET state = 'pending', owner = NULL, lease_until = NULL WHERE owner = ?1 AND state = 'running'", params![owner])?;
            Ok(())
        })?;
        self.changes.bump();
        Ok(())
    }

    fn reap(&self, now: i64) -> Result<(), StoreError> {
        if self.write(|tx| reap_in(tx, now))? {
            self.changes.bump();
        }
        Ok(())
    }

    fn leases(&self, owner: &str) -> Result<(u64, u64), StoreError> {
        let db = self.db();
        let count = |table: &str| -> Result<u64, StoreError> {
            Ok(db.query_row(&format!("SELECT COUNT(*) FROM {table} WHERE owner = ?1 AND state = 'running'"), params![owner], |r| r.get::<_, i64>(0))? as u64)
        };
        Ok((count("bakes")?, count("job_frames")?))
    }

    fn collect(&self, cutoff: i64) -> Result<Collected, StoreError> {
        let collected = self.write(|tx| {
            let finished = "SELECT id FROM jobs j WHERE j.created < ?1
                 AND NOT EXISTS (SELECT 1 FROM job_frames f WHERE f.job = j.id AND f.state IN ('pending', 'running'))";
            let frames = tx.execute(&format!("DELETE FROM job_frames WHERE job IN ({finished})"), params![cutoff])?;
            let jobs = tx.execute("DELETE FROM jobs WHERE created < ?1 AND NOT EXISTS (SELECT 1 FROM job_frames f WHERE f.job = jobs.id)", params![cutoff])?;
            let keys = tx.execute("DELETE FROM idempotency WHERE created < ?1", params![cutoff])?;
            let bakes = tx.execute(
                "DELETE FROM bakes WHERE created < ?1 AND state IN ('failed', 'canceled') AND NOT EXISTS (SELECT 1 FROM jobs j WHERE j.bake = bakes.id)",
                params![cutoff],
            )?;
            Ok(Collected { jobs: jobs as u64, frames: frames as u64, keys: keys as u64, bakes: bakes as u64 })
        })?;
        if collected.bakes > 0 {
            self.changes.unsettle();
        }
        Ok(collected)
    }

    fn idempotent(&self, key: &str, request: &str) -> Result<String, StoreError> {
        let db = self.db();
        db.execute("INSERT INTO idempotency (key, id, created) VALUES (?1, ?2, ?3) ON CONFLICT DO NOTHING", params![key, request, now_nanos()])?;
        Ok(db.query_row("SELECT id FROM idempotency WHERE key = ?1", params![key], |r| r.get(0))?)
    }

    fn counts(&self) -> Result<Vec<(String, u64)>, StoreError> {
        let db = self.db();
        let mut stmt = db.prepare("SELECT state, COUNT(*) FROM bakes GROUP BY state")?;
        let rows = stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)? as u64)))?;
        Ok(rows.collect::<Result<Vec<_>, _>>()?)
    }

    fn job_frame_counts(&self) -> Result<Vec<(String, u64)>, StoreError> {
        let db = self.db();
        let mut stmt = db.prepare("SELECT state, COUNT(*) FROM job_frames GROUP BY state")?;
        let rows = stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)? as u64)))?;
        Ok(rows.collect::<Result<Vec<_>, _>>()?)
    }

    fn pinned_frames(&self) -> Result<Vec<PinnedFrame>, StoreError> {
        let db = self.db();
        let mut stmt = db.prepare(
            // The jobs still rendering first (through the state index), then their done frames:
            // linear in the frames, where a per-frame EXISTS was quadratic in a job's size.
            "WITH active AS (SELECT DISTINCT job FROM job_frames WHERE state IN ('pending', 'running'))
             SELECT j.bake, j.format, j.width, j.height, f.frame
             FROM active a JOIN jobs j ON j.id = a.job JOIN job_frames f ON f.job = a.job
             WHERE f.state = 'done'",
        )?;
        let rows = stmt.query_map([], |r| Ok(PinnedFrame { bake: r.get(0)?, format: r.get(1)?, width: r.get(2)?, height: r.get(3)?, frame: r.get(4)? }))?;
        Ok(rows.collect::<Result<Vec<_>, _>>()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open() -> (tempfile::TempDir, Sqlite) {
        let dir = tempfile::tempdir().unwrap();
        let db = Sqlite::open(&dir.path().join("hairbake.db"), Default::default()).unwrap();
        (dir, db)
    }

    crate::service::records::conformance::conformance_suite!(|| {
        let (dir, db) = open();
        Some((Box::new(dir) as Box<dyn std::any::Any>, Box::new(db) as Box<dyn Records>))
    });

    #[test]
    fn pinned_frames_are_the_done_frames_of_jobs_still_rendering_at_farm_scale() {
        let (_dir, db) = open();
        db.submit("b", "{}", 8).unwrap();
        db.execute("UPDATE bakes SET state = 'succeeded'");
        // One job of 40,000 frames, all done but one; one finished job of 100.
        let big = Job { id: "big".into(), bake: "b".into(), priority: 0, format: "png".into(), width: 8, height: 8 };
        let done = Job { id: "done".into(), bake: "b".into(), priority: 0, format: "png".into(), width: 16, height: 16 };
        db.insert_job(&big, 0..=39_999).unwrap();
        db.insert_job(&done, 0..=99).unwrap();
        db.execute("UPDATE job_frames SET state = 'done' WHERE NOT (job = 'big' AND frame = 0)");
        let started = std::time::Instant::now();
        let pinned = db.pinned_frames().unwrap();
        eprintln!("pinned_frames over 40,100 job frames: {:?}", started.elapsed());
        assert_eq!(pinned.len(), 39_999);
        assert!(pinned.iter().all(|p| p.width == 8 && p.frame != 0 && p.bake == "b"));
        db.execute("UPDATE job_frames SET state = 'done'");
        assert!(db.pinned_frames().unwrap().is_empty());
    }

    #[test]
    fn a_database_from_before_versioned_migrations_is_brought_up_to_date_keeping_its_records() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("hairbake.db");
        {
            // The schema of the first service, before the plan, crash count and key-time columns.
            let db = Connection::open(&path).unwrap();
            db.execute_batch(
                "CREATE TABLE bakes (id TEXT PRIMARY KEY, request TEXT NOT NULL, state TEXT NOT NULL, error TEXT, seconds REAL, created INTEGER NOT NULL);
                 CREATE TABLE jobs (id TEXT PRIMARY KEY, bake TEXT NOT NULL, priority INTEGER NOT NULL, format TEXT NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, created INTEGER NOT NULL);
                 CREATE TABLE job_frames (job TEXT NOT NULL, frame INTEGER NOT NULL, state TEXT NOT NULL, error TEXT, PRIMARY KEY (job, frame));
                 CREATE TABLE idempotency (key TEXT PRIMARY KEY, id TEXT NOT NULL);
                 INSERT INTO bakes VALUES ('done', '{}', 'succeeded', NULL, 1.5, 1);
                 INSERT INTO bakes VALUES ('interrupted', '{}', 'running', NULL, NULL, 2);
                 INSERT INTO idempotency VALUES ('k', 'done');",
            )
            .unwrap();
        }
        let db = Sqlite::open(&path, Default::default()).unwrap();
        let version: u32 = db.db().query_row("PRAGMA user_version", [], |r| r.get(0)).unwrap();
        assert_eq!(version, MIGRATIONS.len() as u32);
        let done = db.get("done").unwrap().unwrap();
        assert_eq!((done.state, done.seconds, done.attempt), (State::Succeeded, Some(1.5), 0));
        assert_eq!(db.idempotent("k", "other").unwrap(), "done");
        // A bake running when the old server stopped has no lease: the first claim reaps it.
        let claim = db.claim_bake("w", now_nanos(), now_nanos() + 1_000_000_000).unwrap().unwrap();
        assert_eq!((claim.id.as_str(), claim.attempt), ("interrupted", 1));
        drop(db);
        // Opened again, nothing is applied twice.
        let db = Sqlite::open(&path, Default::default()).unwrap();
        assert_eq!(db.get("interrupted").unwrap().unwrap().state, State::Running);
    }

    #[test]
    fn a_database_from_a_newer_build_is_refused_naming_the_versions() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("hairbake.db");
        Connection::open(&path).unwrap().pragma_update(None, "user_version", 99).unwrap();
        let e = Sqlite::open(&path, Default::default()).err().unwrap().to_string();
        assert!(e.contains("version 99") && e.contains("newer hairbake"), "{e}");
    }
}
