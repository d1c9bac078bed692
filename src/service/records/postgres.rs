//! The records in PostgreSQL (`--database postgres://USER@HOST/DB`): the queue of record that many
//! API nodes and workers share. Workers claim with `FOR UPDATE SKIP LOCKED`, so claims never wait
//! on each other; submissions take a transaction-scoped advisory lock, so that the queue's
//! capacity holds across nodes and identical submissions on two nodes make one record (the
//! bake's content id is the primary key).
//!
//! The client is rust-postgres' blocking one. It runs a runtime of its own, which must not be
//! entered from a thread of the service's runtime, so every connection lives on a thread of its
//! own (`CONNECTIONS` of them) and calls reach it through a channel: a call blocks its caller for
//! one round trip, as a SQLite statement blocks it for one write. A connection that broke is made
//! again on its next call.
//!
//! Schema versions are rows of `schema_migrations`, applied at open from `migrations/postgres/`
//! under a session-level advisory lock (a second node starting at once waits, then finds them
//! done); each migration runs in a transaction with its row.

use super::*;
use std::sync::Arc;
use std::sync::mpsc;

/// The versioned migrations, in order: (version, file's text).
const MIGRATIONS: [(i32, &str); 4] = [
    (1, include_str!("migrations/postgres/0001_records.sql")),
    (2, include_str!("migrations/postgres/0002_claim_index.sql")),
    (3, include_str!("migrations/postgres/0003_jobs_order.sql")),
    (4, include_str!("migrations/postgres/0004_bakes_order.sql")),
];

/// Connections (and their threads) per process.
const CONNECTIONS: usize = 4;

/// The advisory lock keys: migrations, and submissions (the queue's capacity).
const MIGRATION_LOCK: i64 = 0x6861_6972_6d69_6772;
const SUBMIT_LOCK: i64 = 0x6861_6972_7375_626d;

type Task = Box<dyn FnOnce(&mut Connection) + Send>;

/// One connection, made again when it broke.
struct Connection {
    config: ::postgres::Config,
    client: Option<::postgres::Client>,
}

impl Connection {
    fn client(&mut self) -> Result<&mut ::postgres::Client, StoreError> {
        if self.client.as_ref().is_none_or(|c| c.is_closed()) {
            self.client = Some(self.config.connect(::postgres::NoTls)?);
        }
        Ok(self.client.as_mut().expect("connected"))
    }
}

pub struct Postgres {
    tasks: Mutex<Option<mpsc::Sender<Task>>>,
    threads: Mutex<Vec<std::thread::JoinHandle<()>>>,
    changes: Arc<Changes>,
    #[cfg_attr(not(test), allow(dead_code))]
    config: ::postgres::Config,
}

/// `url` without its password, for messages: the password of `USER:PASSWORD@` and the value of
/// any `password` parameter (`?password=...`, or `password=...` in a key=value string).
pub fn redacted(url: &str) -> String {
    let mut out = match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let user = &url[scheme + 3..at];
            let user = user.split(':').next().unwrap_or("");
            format!("{}{user}{}", &url[..scheme + 3], &url[at..])
        }
        _ => url.to_string(),
    };
    let mut from = 0;
    while let Some(i) = out[from..].to_ascii_lowercase().find("password=").map(|i| i + from) {
        let start = i + "password=".len();
        let end = out[start..].find(['&', ' ']).map_or(out.len(), |e| start + e);
        out.replace_range(start..end, "<redacted>");
        from = start + "<redacted>".len();
    }
    out
}

impl Postgres {
    /// Connects to `url` (a `postgres://` URL or a key=value string), applies the migrations the
    /// database has not had, and starts the connection threads.
    pub fn open(url: &str, changes: Arc<Changes>) -> Result<Postgres, StoreError> {
        let config: ::postgres::Config =
            url.parse().map_err(|e| StoreError::open(format!("--database {}: not a PostgreSQL connection string", redacted(url)), e))?;
        Postgres::open_config(config, &redacted(url), changes)
    }

    /// `open` with a parsed configuration; `label` names the database in errors.
    pub fn open_config(mut config: ::postgres::Config, label: &str, changes: Arc<Changes>) -> Result<Postgres, StoreError> {
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(std::time::Duration::from_secs(10));
        }
        // As libpq does: a password not in the URL may come from PGPASSWORD (a Secret's, say).
        if config.get_password().is_none()
            && let Ok(password) = std::env::var("PGPASSWORD")
        {
            config.password(password);
        }
        config.application_name("hairbake");
        // Every client is made, used and dropped on its own thread, never on the caller's
        // (which may be one of the service's runtime).
        let (tx, rx) = mpsc::channel::<Task>();
        let rx = Arc::new(Mutex::new(rx));
        let mut threads = Vec::new();
        for i in 0..CONNECTIONS {
            let rx = rx.clone();
            let mut connection = Connection { config: config.clone(), client: None };
            let thread = std::thread::Builder::new()
                .name(format!("hairbake-pg{i}"))
                .spawn(move || {
                    loop {
                        let task = rx.lock().unwrap_or_else(|e| e.into_inner()).recv();
                        match task {
                            Ok(task) => task(&mut connection),
                            Err(_) => break,
                        }
                    }
                })
                .map_err(|e| StoreError::open("starting a database thread", e))?;
            threads.push(thread);
        }
        let db = Postgres { tasks: Mutex::new(Some(tx)), threads: Mutex::new(threads), changes, config };
        db.call(|_| Ok(())).map_err(|e| StoreError::open(format!("connecting to {label}"), e))?;
        db.call(migrate).map_err(|e| StoreError::open(format!("migrating {label}"), e))?;
        Ok(db)
    }

    /// Runs `f` on a connection thread and waits for its answer.
    fn call<T: Send + 'static>(&self, f: impl FnOnce(&mut ::postgres::Client) -> Result<T, StoreError> + Send + 'static) -> Result<T, StoreError> {
        let (tx, rx) = mpsc::sync_channel(1);
        let task: Task = Box::new(move |c: &mut Connection| {
            let _ = tx.send(c.client().and_then(f));
        });
        let sent = self.tasks.lock().unwrap_or_else(|e| e.into_inner()).as_ref().map(|t| t.send(task));
        if !matches!(sent, Some(Ok(()))) {
            return Err(StoreError::open("the database", std::io::Error::other("its connections are closed")));
        }
        rx.recv().map_err(|_| StoreError::open("the database", std::io::Error::other("a connection thread ended")))?
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        self.tasks.lock().unwrap_or_else(|e| e.into_inner()).take();
        for t in self.threads.lock().unwrap_or_else(|e| e.into_inner()).drain(..) {
            let _ = t.join();
        }
    }
}

fn migrate(client: &mut ::postgres::Client) -> Result<(), StoreError> {
    client.execute("SELECT pg_advisory_lock($1)", &[&MIGRATION_LOCK])?;
    let result = (|| -> Result<(), StoreError> {
        client.batch_execute("CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, applied BIGINT NOT NULL)")?;
        let version: i32 = client.query_one("SELECT COALESCE(MAX(version), 0) FROM schema_migrations", &[])?.get(0);
        let latest = MIGRATIONS[MIGRATIONS.len() - 1].0;
        if version > latest {
            return Err(StoreError::open(
                "the database",
                std::io::Error::other(format!("its schema is version {version}, made by a newer hairbake; this one knows up to {latest}")),
            ));
        }
        for (v, sql) in MIGRATIONS {
            if v <= version {
                continue;
            }
            let mut tx = client.transaction()?;
            tx.batch_execute(sql).map_err(|e| StoreError::open(format!("applying migration {v}"), e))?;
            tx.execute("INSERT INTO schema_migrations (version, applied) VALUES ($1, $2)", &[&v, &now_nanos()])?;
            tx.commit()?;
        }
        Ok(())
    })();
    client.execute("SELECT pg_advisory_unlock($1)", &[&MIGRATION_LOCK])?;
    result
}

const RECORD: &str = "SELECT id, request, state, error, seconds, plan, done, total, attempt, created FROM bakes WHERE id = $1";

fn record_row(r: &::postgres::Row) -> Record {
    Record {
        id: r.get(0),
        request: r.get(1),
        state: State::parse(r.get(2)),
        error: r.get(3),
        seconds: r.get(4),
        plan: r.get(5),
        done: r.get::<_, i64>(6).max(0) as u64,
        total: r.get::<_, i64>(7).max(0) as u64,
        attempt: r.get(8),
        created: r.get(9),
    }
}

fn job_row(r: &::postgres::Row) -> Job {
    Job {
        id: r.get(0),
        bake: r.get(1),
        priority: r.get(2),
        format: r.get(3),
        width: r.get::<_, i32>(4).max(0) as u32,
        height: r.get::<_, i32>(5).max(0) as u32,
    }
}

/// `Records::reap` on `c`; true if anything changed.
fn reap_on(c: &mut impl ::postgres::GenericClient, now: i64) -> Result<bool, StoreError> {
    let max = MAX_CRASHES as i32;
    let bakes = c.execute(
        "UPDATE bakes SET
             state = CASE WHEN cancel THEN 'canceled' WHEN crashes + 1 >= $2 THEN 'failed' ELSE 'queued' END,
             error = CASE WHEN cancel THEN NULL WHEN crashes + 1 >= $2 THEN $3::TEXT ELSE NULL END,
             crashes = crashes + 1, owner = NULL, lease_until = NULL, cancel = FALSE
         WHERE state = 'running' AND (lease_until IS NULL OR lease_until < $1)",
        &[&now, &max, &crashed_bake_error()],
    )?;
    let frames = c.execute(
        "UPDATE job_frames SET
             state = CASE WHEN crashes + 1 >= $2 THEN 'failed' ELSE 'pending' END,
             error = CASE WHEN crashes + 1 >= $2 THEN $3::TEXT ELSE NULL END,
             crashes = crashes + 1, owner = NULL, lease_until = NULL
         WHERE state = 'running' AND (lease_until IS NULL OR lease_until < $1)",
        &[&now, &max, &crashed_frame_error()],
    )?;
    Ok(bakes + frames > 0)
}

fn queued_on(c: &mut impl ::postgres::GenericClient) -> Result<u64, StoreError> {
    Ok(c.query_one("SELECT COUNT(*) FROM bakes WHERE state = 'queued'", &[])?.get::<_, i64>(0) as u64)
}

fn counts_of(c: &mut ::postgres::Client, table: &str) -> Result<Vec<(String, u64)>, StoreError> {
    let rows = c.query(&format!("SELECT state, COUNT(*) FROM {table} GROUP BY state"), &[])?;
    Ok(rows.iter().map(|r| (r.get::<_, String>(0), r.get::<_, i64>(1) as u64)).collect())
}

impl Records for Postgres {
    fn kind(&self) -> &'static str {
        "postgres"
    }

    fn poll_interval(&self) -> std::time::Duration {
        std::time::Duration::from_millis(500)
    }

    fn get(&self, id: &str) -> Result<Option<Record>, StoreError> {
        let id = id.to_string();
        self.call(move |c| Ok(c.query_opt(RECORD, &[&id])?.as_ref().map(record_row)))
    }

    fn submit(&self, id: &str, request: &str, capacity: u64) -> Result<(Record, Submitted), StoreError> {
        let (id, request) = (id.to_string(), request.to_string());
        let (record, submitted) = self.call(move |c| {
            let mut tx = c.transaction()?;
            tx.execute("SELECT pg_advisory_xact_lock($1)", &[&SUBMIT_LOCK])?;
            // The row locked: a finish, a reap or a collection of this bake waits for the decision.
            let state: Option<State> = tx.query_opt("SELECT state FROM bakes WHERE id = $1 FOR UPDATE", &[&id])?.map(|r| State::parse(r.get(0)));
            let submitted = match state {
                None | Some(State::Failed | State::Canceled) if queued_on(&mut tx)? >= capacity => Submitted::Full,
                None => {
                    tx.execute("INSERT INTO bakes (id, request, state, created) VALUES ($1, $2, 'queued', $3)", &[&id, &request, &now_nanos()])?;
                    Submitted::Inserted
                }
                Some(State::Failed | State::Canceled) => {
                    tx.execute("UPDATE bakes SET state = 'queued', error = NULL, seconds = NULL, crashes = 0, cancel = FALSE WHERE id = $1", &[&id])?;
                    Submitted::Requeued
                }
                Some(State::Running) => {
                    tx.execute("UPDATE bakes SET cancel = FALSE WHERE id = $1", &[&id])?;
                    Submitted::Existing
                }
                Some(_) => Submitted::Existing,
            };
            let record = tx.query_opt(RECORD, &[&id])?.as_ref().map(record_row);
            tx.commit()?;
            let record = record.unwrap_or_else(|| Record::queued(&id, &request));
            Ok((record, submitted))
        })?;
        if submitted != Submitted::Full {
            self.changes.bump();
        }
        Ok((record, submitted))
    }

    fn queued(&self) -> Result<u64, StoreError> {
        self.call(|c| queued_on(c))
    }

    fn cancel(&self, id: &str) -> Result<Option<Cancel>, StoreError> {
        let id = id.to_string();
        let out = self.call(move |c| {
            let mut tx = c.transaction()?;
            let state: Option<State> = tx.query_opt("SELECT state FROM bakes WHERE id = $1 FOR UPDATE", &[&id])?.map(|r| State::parse(r.get(0)));
            let out = match state {
                None => None,
                Some(State::Queued | State::Canceled) => {
                    tx.execute("UPDATE bakes SET state = 'canceled' WHERE id = $1", &[&id])?;
                    Some(Cancel::Canceled)
                }
                Some(State::Running) => {
                    tx.execute("UPDATE bakes SET cancel = TRUE WHERE id = $1", &[&id])?;
                    Some(Cancel::Stopping)
                }
                Some(s) => Some(Cancel::Ended(s)),
            };
            tx.commit()?;
            Ok(out)
        })?;
        self.changes.bump();
        Ok(out)
    }

    fn recompute(&self, id: &str) -> Result<bool, StoreError> {
        let id = id.to_string();
        let n = self.call(move |c| Ok(c.execute("UPDATE bakes SET state = 'queued', error = NULL, crashes = 0 WHERE id = $1 AND state = 'succeeded'", &[&id])?))?;
        if n == 1 {
            self.changes.unsettle();
            self.changes.bump();
        }
        Ok(n == 1)
    }

    fn set_plan(&self, id: &str, plan: &str) -> Result<(), StoreError> {
        let (id, plan) = (id.to_string(), plan.to_string());
        self.call(move |c| Ok(c.execute("UPDATE bakes SET plan = $2 WHERE id = $1", &[&id, &plan]).map(|_| ())?))
    }

    fn claim_bake(&self, owner: &str, now: i64, lease_until: i64) -> Result<Option<BakeClaim>, StoreError> {
        let owner = owner.to_string();
        let (claim, reaped) = self.call(move |c| {
            let reaped = reap_on(c, now)?;
            let row = c.query_opt(
                "UPDATE bakes SET state = 'running', attempt = attempt + 1, owner = $1, lease_until = $2, cancel = FALSE, done = 0, total = 0, error = NULL
                 WHERE id = (SELECT id FROM bakes WHERE state = 'queued' ORDER BY created, id LIMIT 1 FOR UPDATE SKIP LOCKED)
                 RETURNING id, request, attempt",
                &[&owner, &lease_until],
            )?;
            Ok((row.map(|r| BakeClaim { id: r.get(0), request: r.get(1), attempt: r.get(2) }), reaped))
        })?;
        if claim.is_some() || reaped {
            self.changes.bump();
        }
        Ok(claim)
    }

    fn renew_bake(&self, claim: &BakeClaim, lease_until: i64, done: u64, total: u64) -> Result<Renewal, StoreError> {
        let claim = claim.clone();
        let cancel: Option<bool> = self.call(move |c| {
            Ok(c.query_opt(
                "UPDATE bakes SET lease_until = $3, done = $4, total = $5 WHERE id = $1 AND attempt = $2 AND state = 'running' RETURNING cancel",
                &[&claim.id, &claim.attempt, &lease_until, &(done as i64), &(total as i64)],
            )?
            .map(|r| r.get(0)))
        })?;
        Ok(cancel.map_or(Renewal::Lost, |cancel| Renewal::Held { cancel }))
    }

    fn finish_bake(&self, claim: &BakeClaim, outcome: &BakeOutcome) -> Result<Option<State>, StoreError> {
        let (state, error, seconds, crashes) = outcome.columns("CASE WHEN cancel THEN 'canceled' ELSE 'queued' END");
        let error = error.map(str::to_string);
        let sql = format!(
            "UPDATE bakes SET state = {state}, error = $3::TEXT,
                 seconds = CASE WHEN {state} = 'queued' THEN NULL ELSE $4::DOUBLE PRECISION END,
                 crashes = {crashes}, owner = NULL, lease_until = NULL, cancel = FALSE
             WHERE id = $1 AND attempt = $2 AND state = 'running' RETURNING state"
        );
        let claim = claim.clone();
        let stored: Option<String> = self.call(move |c| Ok(c.query_opt(&sql, &[&claim.id, &claim.attempt, &error, &seconds])?.map(|r| r.get(0))))?;
        let stored = stored.map(|s| State::parse(&s));
        if stored.is_some_and(|s| s != State::Succeeded) {
            self.changes.unsettle();
        }
        self.changes.bump();
        Ok(stored)
    }

    fn insert_job(&self, job: &Job, frames: std::ops::RangeInclusive<u32>) -> Result<bool, StoreError> {
        let job = job.clone();
        let new = self.call(move |c| {
            let mut tx = c.transaction()?;
            let n = tx.execute(
                "INSERT INTO jobs (id, bake, priority, format, width, height, created) VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT DO NOTHING",
                &[&job.id, &job.bake, &job.priority, &job.format, &(job.width as i32), &(job.height as i32), &now_nanos()],
            )?;
            if n == 1 {
                // One statement for every frame.
                tx.execute(
                    "INSERT INTO job_frames (job, frame, state) SELECT $1, f, 'pending' FROM generate_series($2::BIGINT, $3::BIGINT) AS f",
                    &[&job.id, &(*frames.start() as i64), &(*frames.end() as i64)],
                )?;
            } else {
                tx.execute("UPDATE jobs SET priority = $2 WHERE id = $1", &[&job.id, &job.priority])?;
                tx.execute("UPDATE job_frames SET state = 'pending', error = NULL, crashes = 0 WHERE job = $1 AND state = 'failed'", &[&job.id])?;
            }
            tx.commit()?;
            Ok(n == 1)
        })?;
        self.changes.bump();
        Ok(new)
    }

    fn job(&self, id: &str) -> Result<Option<Job>, StoreError> {
        let id = id.to_string();
        self.call(move |c| Ok(c.query_opt("SELECT id, bake, priority, format, width, height FROM jobs WHERE id = $1", &[&id])?.as_ref().map(job_row)))
    }

    fn job_frames(&self, id: &str) -> Result<Vec<(u32, FrameState, Option<String>)>, StoreError> {
        let id = id.to_string();
        self.call(move |c| {
            let rows = c.query("SELECT frame, state, error FROM job_frames WHERE job = $1 ORDER BY frame", &[&id])?;
            Ok(rows.iter().map(|r| (r.get::<_, i64>(0) as u32, FrameState::parse(r.get(1)), r.get(2))).collect())
        })
    }

    fn bakes_page(&self, state: Option<State>, before: Option<&str>, limit: u32) -> Result<Vec<Record>, StoreError> {
        let before = before.map(str::to_string);
        let state = state.map(|s| s.as_str().to_string());
        self.call(move |c| {
            let (created, id): (i64, String) = match before.as_ref().map(|b| (b, super::parse_cursor(b))) {
                Some((_, Some(key))) => key,
                Some((b, None)) => c
                    .query_opt("SELECT created, id FROM bakes WHERE id = $1", &[b])?
                    .map(|r| (r.get(0), r.get(1)))
                    .ok_or_else(|| StoreError::UnknownBake(b.clone()))?,
                None => (i64::MAX, String::new()),
            };
            let rows = match &state {
                Some(st) => c.query(
                    "SELECT id, request, state, error, seconds, plan, done, total, attempt, created FROM bakes WHERE state = $1 AND (created, id) < ($2, $3) ORDER BY created DESC, id DESC LIMIT $4",
                    &[st, &created, &id, &(limit as i64)],
                )?,
                None => c.query(
                    "SELECT id, request, state, error, seconds, plan, done, total, attempt, created FROM bakes WHERE (created, id) < ($1, $2) ORDER BY created DESC, id DESC LIMIT $3",
                    &[&created, &id, &(limit as i64)],
                )?,
            };
            Ok(rows.iter().map(record_row).collect())
        })
    }

    fn jobs_page(&self, after: Option<&str>, limit: u32) -> Result<Vec<Job>, StoreError> {
        let after = after.map(str::to_string);
        self.call(move |c| {
            let (created, id): (i64, String) = match &after {
                Some(a) => c
                    .query_opt("SELECT created, id FROM jobs WHERE id = $1", &[a])?
                    .map(|r| (r.get(0), r.get(1)))
                    .ok_or_else(|| StoreError::UnknownJob(a.clone()))?,
                None => (i64::MIN, String::new()),
            };
            let rows = c.query(
                "SELECT id, bake, priority, format, width, height FROM jobs WHERE (created, id) > ($1, $2) ORDER BY created, id LIMIT $3",
                &[&created, &id, &(limit as i64)],
            )?;
            Ok(rows.iter().map(job_row).collect())
        })
    }

    fn claim_frame(&self, owner: &str, now: i64, lease_until: i64) -> Result<Option<FrameClaim>, StoreError> {
        let owner = owner.to_string();
        let (claim, changed) = self.call(move |c| {
            let mut changed = reap_on(c, now)?;
            changed |= c.execute(
                "UPDATE job_frames SET state = 'failed', error = 'the bake did not succeed'
                 WHERE state = 'pending' AND job IN
                   (SELECT j.id FROM jobs j JOIN bakes b ON b.id = j.bake WHERE b.state IN ('failed', 'canceled'))",
                &[],
            )? > 0;
            // The first job in priority order whose bake succeeded and that has a pending frame,
            // then its first pending frame no other claim holds: both through indexes, so a
            // claim costs the jobs it walks past, not the frames queued. A job whose pending
            // frames other workers hold at this moment is passed over and the next one tried.
            let mut passed: Vec<String> = Vec::new();
            let row = loop {
                // Walked in the claim index's order, with the bake and a pending frame looked up
                // per job by scalar subqueries the planner cannot turn into joins: as a join (or
                // EXISTS, a semi-join) a table fresh from a big job, not yet analysed, was
                // planned from the bake and sorted all its jobs (16 ms at 1,000 jobs against 0.3).
                let Some(job) = c.query_opt(
                    "SELECT j.id FROM jobs j
                     WHERE NOT (j.id = ANY($1))
                       AND (SELECT b.state FROM bakes b WHERE b.id = j.bake) = 'succeeded'
                       AND (SELECT f.frame FROM job_frames f WHERE f.job = j.id AND f.state = 'pending' LIMIT 1) IS NOT NULL
                     ORDER BY j.priority DESC, j.created, j.id LIMIT 1",
                    &[&passed],
                )?
                else {
                    break None;
                };
                let job: String = job.get(0);
                let row = c.query_opt(
                    "WITH next AS (
                         SELECT f.job, f.frame FROM job_frames f
                         WHERE f.state = 'pending' AND f.job = $3 ORDER BY f.frame LIMIT 1
                         FOR UPDATE SKIP LOCKED)
                     UPDATE job_frames f SET state = 'running', attempt = f.attempt + 1, owner = $1, lease_until = $2, error = NULL
                     FROM next WHERE f.job = next.job AND f.frame = next.frame AND f.state = 'pending'
                     RETURNING f.job, f.frame, f.attempt",
                    &[&owner, &lease_until, &job],
                )?;
                if row.is_some() || passed.len() >= 64 {
                    break row;
                }
                passed.push(job);
            };
            let Some(row) = row else { return Ok((None, changed)) };
            let (job_id, frame, attempt): (String, i64, i64) = (row.get(0), row.get(1), row.get(2));
            let job = c.query_one("SELECT id, bake, priority, format, width, height FROM jobs WHERE id = $1", &[&job_id])?;
            Ok((Some(FrameClaim { job: job_row(&job), frame: frame as u32, attempt }), true))
        })?;
        if changed {
            self.changes.bump();
        }
        Ok(claim)
    }

    fn finish_frame(&self, claim: &FrameClaim, state: FrameState, error: Option<&str>) -> Result<bool, StoreError> {
        let (job, frame, attempt, error) = (claim.job.id.clone(), claim.frame as i64, claim.attempt, error.map(str::to_string));
        let n = self.call(move |c| {
            Ok(c.execute(
                "UPDATE job_frames SET state = $4, error = $5, crashes = 0, owner = NULL, lease_until = NULL
                 WHERE job = $1 AND frame = $2 AND attempt = $3 AND state = 'running'",
                &[&job, &frame, &attempt, &state.as_str(), &error],
            )?)
        })?;
        self.changes.bump();
        Ok(n == 1)
    }

    fn renew_frame(&self, claim: &FrameClaim, lease_until: i64) -> Result<bool, StoreError> {
        let (job, frame, attempt) = (claim.job.id.clone(), claim.frame as i64, claim.attempt);
        let n = self.call(move |c| {
            Ok(c.execute(
                "UPDATE job_frames SET lease_until = $4 WHERE job = $1 AND frame = $2 AND attempt = $3 AND state = 'running'",
                &[&job, &frame, &attempt, &lease_until],
            )?)
        })?;
        Ok(n == 1)
    }

    fn release(&self, owner: &str) -> Result<(), StoreError> {
        let owner = owner.to_string();
        self.call(move |c| {
            let mut tx = c.transaction()?;
            tx.execute(
                "UPDATE bakes SET state = CASE WHEN cancel THEN 'canceled' ELSE 'queued' END, owner = NULL, lease_until = NULL, cancel = FALSE
                 WHERE owner = $1 AND state = 'running'",
                &[&owner],
            )?;
            tx.execute("UPDATE job_frames SET state = 'pending', owner = NULL, lease_until = NULL WHERE owner = $1 AND state = 'running'", &[&owner])?;
            tx.commit()?;
            Ok(())
        })?;
        self.changes.bump();
        Ok(())
    }

    fn reap(&self, now: i64) -> Result<(), StoreError> {
        if self.call(move |c| reap_on(c, now))? {
            self.changes.bump();
        }
        Ok(())
    }

    fn leases(&self, owner: &str) -> Result<(u64, u64), StoreError> {
        let owner = owner.to_string();
        self.call(move |c| {
            let row = c.query_one(
                "SELECT (SELECT COUNT(*) FROM bakes WHERE owner = $1 AND state = 'running'),
                        (SELECT COUNT(*) FROM job_frames WHERE owner = $1 AND state = 'running')",
                &[&owner],
            )?;
            Ok((row.get::<_, i64>(0) as u64, row.get::<_, i64>(1) as u64))
        })
    }

    fn collect(&self, cutoff: i64) -> Result<Collected, StoreError> {
        let collected = self.call(move |c| {
            let mut tx = c.transaction()?;
            let finished = "SELECT id FROM jobs j WHERE j.created < $1
                 AND NOT EXISTS (SELECT 1 FROM job_frames f WHERE f.job = j.id AND f.state IN ('pending', 'running'))";
            let frames = tx.execute(&format!("DELETE FROM job_frames WHERE job IN ({finished})"), &[&cutoff])?;
            let jobs = tx.execute("DELETE FROM jobs WHERE created < $1 AND NOT EXISTS (SELECT 1 FROM job_frames f WHERE f.job = jobs.id)", &[&cutoff])?;
            let keys = tx.execute("DELETE FROM idempotency WHERE created < $1", &[&cutoff])?;
            let bakes = tx.execute(
                "DELETE FROM bakes WHERE created < $1 AND state IN ('failed', 'canceled') AND NOT EXISTS (SELECT 1 FROM jobs j WHERE j.bake = bakes.id)",
                &[&cutoff],
            )?;
            tx.commit()?;
            Ok(Collected { jobs, frames, keys, bakes })
        })?;
        if collected.bakes > 0 {
            self.changes.unsettle();
        }
        Ok(collected)
    }

    fn idempotent(&self, key: &str, request: &str) -> Result<String, StoreError> {
        let (key, request) = (key.to_string(), request.to_string());
        self.call(move |c| {
            c.execute("INSERT INTO idempotency (key, id, created) VALUES ($1, $2, $3) ON CONFLICT DO NOTHING", &[&key, &request, &now_nanos()])?;
            Ok(c.query_one("SELECT id FROM idempotency WHERE key = $1", &[&key])?.get(0))
        })
    }

    fn counts(&self) -> Result<Vec<(String, u64)>, StoreError> {
        self.call(|c| counts_of(c, "bakes"))
    }

    fn job_frame_counts(&self) -> Result<Vec<(String, u64)>, StoreError> {
        self.call(|c| counts_of(c, "job_frames"))
    }

    fn pinned_frames(&self) -> Result<Vec<PinnedFrame>, StoreError> {
        self.call(|c| {
            let rows = c.query(
                "WITH active AS (SELECT DISTINCT job FROM job_frames WHERE state IN ('pending', 'running'))
                 SELECT j.bake, j.format, j.width, j.height, f.frame
                 FROM active a JOIN jobs j ON j.id = a.job JOIN job_frames f ON f.job = a.job
                 WHERE f.state = 'done'",
                &[],
            )?;
            Ok(rows
                .iter()
                .map(|r| PinnedFrame {
                    bake: r.get(0),
                    format: r.get(1),
                    width: r.get::<_, i32>(2).max(0) as u32,
                    height: r.get::<_, i32>(3).max(0) as u32,
                    frame: r.get::<_, i64>(4) as u32,
                })
                .collect())
        })
    }
}

/// A database of its own for one test on the server `HAIRBAKE_TEST_POSTGRES` names (dropped with
/// the guard), or None with a message where it names none.
#[cfg(test)]
pub(crate) fn test_database() -> Option<(Box<dyn std::any::Any>, Postgres)> {
    let Ok(url) = std::env::var("HAIRBAKE_TEST_POSTGRES") else {
        eprintln!("skipped: HAIRBAKE_TEST_POSTGRES is not set (.ci/run starts a PostgreSQL server on loopback and sets it)");
        return None;
    };
    struct Guard {
        admin: ::postgres::Config,
        name: String,
    }
    impl Drop for Guard {
        fn drop(&mut self) {
            if let Ok(mut c) = self.admin.connect(::postgres::NoTls) {
                let _ = c.batch_execute(&format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.name));
            }
        }
    }
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let admin: ::postgres::Config = url.parse().expect("HAIRBAKE_TEST_POSTGRES is a connection string");
    let name = format!("hairbake_test_{}_{}_{}", std::process::id(), now_nanos() % 1_000_000_000, NEXT.fetch_add(1, Ordering::SeqCst));
    admin.connect(::postgres::NoTls).expect("connecting to HAIRBAKE_TEST_POSTGRES").batch_execute(&format!("CREATE DATABASE {name}")).unwrap();
    let mut config = admin.clone();
    config.dbname(&name);
    let guard = Guard { admin, name };
    let db = Postgres::open_config(config, "the test database", Default::default()).unwrap();
    Some((Box::new(guard), db))
}

#[cfg(test)]
mod tests {
    use super::*;

    crate::service::records::conformance::conformance_suite!(|| test_database().map(|(g, db)| (g, Box::new(db) as Box<dyn Records>)));

    #[test]
    fn passwords_are_left_out_of_messages() {
        assert_eq!(redacted("postgres://farm:s3cret@db.example:5432/hb"), "postgres://farm@db.example:5432/hb");
        assert_eq!(redacted("postgres://farm@db/hb"), "postgres://farm@db/hb");
        assert_eq!(redacted("host=db user=farm"), "host=db user=farm");
        assert_eq!(redacted("postgres://farm@db/hb?password=s3cret&sslmode=disable"), "postgres://farm@db/hb?password=<redacted>&sslmode=disable");
        assert_eq!(redacted("host=db password=s3cret user=farm"), "host=db password=<redacted> user=farm");
    }

    #[test]
    fn an_unreachable_server_is_a_clear_error_without_the_password() {
        // A port nothing listens on (bound, then closed).
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let e = Postgres::open(&format!("postgres://farm:s3cret@127.0.0.1:{port}/hb"), Default::default()).err().unwrap().to_string();
        assert!(e.contains(&format!("connecting to postgres://farm@127.0.0.1:{port}/hb")) && !e.contains("s3cret"), "{e}");
        let e = Postgres::open("postgres://[nonsense", Default::default()).err().unwrap().to_string();
        assert!(e.contains("not a PostgreSQL connection string"), "{e}");
    }

    #[test]
    fn migrations_apply_once_under_concurrent_starts() {
        let Some((_guard, db)) = test_database() else { return };
        let config = db.config.clone();
        let opened: Vec<_> = (0..3).map(|_| {
            let config = config.clone();
            std::thread::spawn(move || Postgres::open_config(config, "the test database", Default::default()).map(|_| ()))
        }).collect();
        for t in opened {
            t.join().unwrap().unwrap();
        }
        let n: i64 = db.call(|c| Ok(c.query_one("SELECT COUNT(*) FROM schema_migrations", &[])?.get(0))).unwrap();
        assert_eq!(n, MIGRATIONS.len() as i64);
    }
}
