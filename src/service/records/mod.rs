//! The queue of record: bakes, render-farm jobs and their frames, Idempotency-Keys, behind one
//! interface (`Records`) with two implementations, SQLite in `--data` (`sqlite`, the default,
//! one server) and PostgreSQL (`postgres`, many API nodes and workers). Both run the same state
//! machine and the same tests (`conformance`).
//!
//! Work is claimed under a **lease**: a worker (`owner`, one per process) takes the oldest
//! queued bake or the first pending frame, which moves to `running` with its `attempt` counted
//! up and `lease_until` set; the worker renews its leases while it works (`renew`) and ends the
//! work with the attempt it claimed (`finish_bake`, `finish_frame`), which is refused once the
//! lease was lost. A lease that expires (its worker killed or frozen) is reaped by the next claim:
//! the work goes back to the queue with its crash count up, and work whose worker ended
//! `MAX_CRASHES` times in a row ends `failed` instead of looping.
//!
//! Bake states: `queued -> running -> succeeded | failed | canceled`, and back to `queued` when
//! asked for again (failed, canceled), when a stored bake is found unreadable (succeeded), when a
//! run is stopped by shutdown, or when its lease expires. Frames: `pending -> running -> done |
//! failed`, and back to `pending` likewise.

pub mod postgres;
pub mod sqlite;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};

/// What went wrong in the records or the files.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{0}")]
    Sql(#[from] rusqlite::Error),
    #[error("database: {0}")]
    Postgres(#[from] ::postgres::Error),
    #[error("{context}: {source}")]
    Open { context: String, source: Box<dyn std::error::Error + Send + Sync> },
    #[error(transparent)]
    Write(#[from] crate::fsutil::WriteError),
    /// A page was asked for after a job that does not exist.
    #[error("after: no job {0}")]
    UnknownJob(String),
    /// A page was asked for after a bake that does not exist.
    #[error("after: no bake {0}")]
    UnknownBake(String),
    #[error("record {0} vanished")]
    Vanished(String),
    /// The shared tier of the file store (`objects`) failed: out of reach for now (a network
    /// error, a server error, a timeout), or for good (refused credentials, a damaged object).
    #[error("{message}")]
    Objects { message: String, permanent: bool },
}

impl StoreError {
    /// Whether the failure was a full disk (or quota), which passes once space is freed.
    pub fn storage_full(&self) -> bool {
        match self {
            StoreError::Write(w) => w.storage_full,
            StoreError::Sql(rusqlite::Error::SqliteFailure(e, _)) => e.code == rusqlite::ErrorCode::DiskFull,
            StoreError::Postgres(e) => e.code() == Some(&::postgres::error::SqlState::DISK_FULL),
            _ => false,
        }
    }

    /// Whether the failure may pass by itself (a full disk, a shared store out of reach): the
    /// work is kept or handed back and tried again, not failed.
    pub fn transient(&self) -> bool {
        self.storage_full() || matches!(self, StoreError::Objects { permanent: false, .. })
    }

    /// A shared-store failure that waiting will not mend.
    pub(crate) fn damaged(message: String) -> StoreError {
        StoreError::Objects { message, permanent: true }
    }

    pub(crate) fn open(context: impl Into<String>, source: impl std::error::Error + Send + Sync + 'static) -> StoreError {
        StoreError::Open { context: context.into(), source: Box::new(source) }
    }
}

/// What `Records::collect` forgot.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Collected {
    pub jobs: u64,
    pub frames: u64,
    pub keys: u64,
    pub bakes: u64,
}

/// Now, nanoseconds since the epoch (the unit of every time column).
pub fn now_nanos() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}

/// Ends of a worker in a row (a crash, `kill -9`, a lease lost) during one bake or frame after
/// which it fails instead of going back to the queue. A clean stop neither counts nor resets it;
/// a run that ends (succeeded, failed, done) resets it.
pub const MAX_CRASHES: u32 = 3;

/// The error of a bake whose workers ended `MAX_CRASHES` times in a row while running it.
pub fn crashed_bake_error() -> String {
    format!(
        "the server ended {MAX_CRASHES} times in a row while running this bake (crashed, killed or lost its lease); \
         it is not retried on its own: submit it again to retry"
    )
}

/// The error of a frame whose workers ended `MAX_CRASHES` times in a row while rendering it.
pub fn crashed_frame_error() -> String {
    format!("the worker ended {MAX_CRASHES} times in a row while rendering this frame (crashed, killed or lost its lease)")
}

/// A counter bumped on every write (and on bake progress), so that waiters wake on change
/// instead of polling: workers block on the condition variable, event streams on the `watch`
/// channel. Only this process's writes bump it; where other processes write too (PostgreSQL),
/// waiters also wake every `Records::poll_interval`.
pub struct Changes {
    seq: Mutex<u64>,
    cv: Condvar,
    tx: tokio::sync::watch::Sender<u64>,
    /// Bumped after every write that may take a bake out of `succeeded` (or delete it): what a
    /// caller read as succeeded before a bump may be stale after it.
    unsettled: AtomicU64,
}

impl Default for Changes {
    fn default() -> Self {
        Changes { seq: Mutex::new(0), cv: Condvar::new(), tx: tokio::sync::watch::Sender::new(0), unsettled: AtomicU64::new(0) }
    }
}

impl Changes {
    pub fn bump(&self) {
        let mut seq = self.seq.lock().unwrap_or_else(|e| e.into_inner());
        *seq += 1;
        self.tx.send_replace(*seq);
        self.cv.notify_all();
    }

    pub fn current(&self) -> u64 {
        *self.seq.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Blocks until the counter passes `seen` or `timeout` elapses.
    pub fn wait_past(&self, seen: u64, timeout: std::time::Duration) {
        let seq = self.seq.lock().unwrap_or_else(|e| e.into_inner());
        let _ = self.cv.wait_timeout_while(seq, timeout, |s| *s <= seen);
    }

    pub fn subscribe(&self) -> tokio::sync::watch::Receiver<u64> {
        self.tx.subscribe()
    }

    pub fn unsettle(&self) {
        self.unsettled.fetch_add(1, Ordering::SeqCst);
    }

    /// How many writes so far may have taken a bake out of `succeeded`. A bake read as
    /// succeeded after this returned `n` is still succeeded while it returns `n` (for this
    /// process's writes).
    pub fn unsettled(&self) -> u64 {
        self.unsettled.load(Ordering::SeqCst)
    }
}

/// A render-farm job: frames of one bake in one format and size.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    pub id: String,
    pub bake: String,
    pub priority: i64,
    pub format: String,
    pub width: u32,
    pub height: u32,
}

/// The state of one frame of a job.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameState {
    Pending,
    Running,
    Done,
    Failed,
}

impl FrameState {
    pub fn as_str(&self) -> &'static str {
        match self {
            FrameState::Pending => "pending",
            FrameState::Running => "running",
            FrameState::Done => "done",
            FrameState::Failed => "failed",
        }
    }

    pub(crate) fn parse(s: &str) -> FrameState {
        match s {
            "pending" => FrameState::Pending,
            "running" => FrameState::Running,
            "done" => FrameState::Done,
            _ => FrameState::Failed,
        }
    }
}

/// The state of a bake.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum State {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

impl State {
    pub fn as_str(&self) -> &'static str {
        match self {
            State::Queued => "queued",
            State::Running => "running",
            State::Succeeded => "succeeded",
            State::Failed => "failed",
            State::Canceled => "canceled",
        }
    }

    pub(crate) fn parse(s: &str) -> State {
        match s {
            "queued" => State::Queued,
            "running" => State::Running,
            "succeeded" => State::Succeeded,
            "canceled" => State::Canceled,
            _ => State::Failed,
        }
    }
}

/// One bake record.
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    pub id: String,
    /// The normalised request, as JSON.
    pub request: String,
    pub state: State,
    pub error: Option<String>,
    /// Seconds the bake took, once finished.
    pub seconds: Option<f64>,
    /// The occlusion plan the bake followed (JSON), once it ran.
    pub plan: Option<String>,
    /// Work done and in all of the running attempt, as its worker last renewed its lease.
    pub done: u64,
    pub total: u64,
    /// Claims so far (the running attempt's number while running).
    pub attempt: i64,
    /// When it was first submitted (nanoseconds since the Unix epoch; 0 for one never recorded).
    pub created: i64,
}

/// The cursor of a bakes page that ends at `record`: its place in the order, `<created>.<id>`,
/// which still holds after the bake itself is collected (a bake id names a place only while the
/// bake exists).
pub fn cursor(record: &Record) -> String {
    format!("{}.{}", record.created, record.id)
}

/// The place a `cursor` names, or `None` if `s` is not one (then it is taken as a bake id).
pub fn parse_cursor(s: &str) -> Option<(i64, String)> {
    let (created, id) = s.split_once('.')?;
    // Digits only: `parse` alone would take a sign; it refuses an empty or overlong number.
    if id.is_empty() || !created.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some((created.parse().ok()?, id.to_string()))
}

/// What a submission did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Submitted {
    /// A new record, queued.
    Inserted,
    /// A failed or canceled bake, queued again.
    Requeued,
    /// Already there, and left as it is (queued, running, succeeded); a running bake a DELETE
    /// was stopping is asked to run on instead (or to be queued again once it has stopped).
    Existing,
    /// It would have been queued, but the queue holds `capacity` bakes already: nothing changed.
    Full,
}

/// A bake claimed by a worker.
#[derive(Clone, Debug, PartialEq)]
pub struct BakeClaim {
    pub id: String,
    pub request: String,
    pub attempt: i64,
}

/// A job frame claimed by a worker.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameClaim {
    pub job: Job,
    pub frame: u32,
    pub attempt: i64,
}

/// How a worker's run of a bake ended.
#[derive(Clone, Debug, PartialEq)]
pub enum BakeOutcome {
    Succeeded { seconds: f64 },
    Failed { error: String, seconds: f64 },
    /// Stopped before the end: by a user's DELETE (it ends `canceled`) or by shutdown or a lost
    /// lease (back to `queued`). The records decide which from the cancel request they hold, so a
    /// resubmission racing the stop is never lost.
    Stopped { seconds: f64 },
}

impl BakeOutcome {
    /// The SQL of the state it stores (`stopped`: the dialect's expression for a stopped run,
    /// canceled if a DELETE asked for it, else queued), its error, its seconds, and the SQL of
    /// the crash count after it (a run that ended starts it again; a stopped one leaves it).
    pub(crate) fn columns<'a>(&'a self, stopped: &'a str) -> (&'a str, Option<&'a str>, f64, &'static str) {
        match self {
            BakeOutcome::Succeeded { seconds } => ("'succeeded'", None, *seconds, "0"),
            BakeOutcome::Failed { error, seconds } => ("'failed'", Some(error.as_str()), *seconds, "0"),
            BakeOutcome::Stopped { seconds } => (stopped, None, *seconds, "crashes"),
        }
    }
}

impl Record {
    /// A bake as `submit` records it: queued, never run.
    pub(crate) fn queued(id: &str, request: &str) -> Record {
        Record { id: id.into(), request: request.into(), state: State::Queued, error: None, seconds: None, plan: None, done: 0, total: 0, attempt: 0, created: 0 }
    }
}

/// What a renewal of a bake's lease found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Renewal {
    /// Still this worker's; `cancel`: a DELETE asks it to stop.
    Held { cancel: bool },
    /// The lease expired and the bake went back to the queue (or to another worker): stop.
    Lost,
}

/// A DELETE's effect.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cancel {
    /// Was queued: now canceled.
    Canceled,
    /// Is running: its worker is asked to stop (it ends canceled).
    Stopping,
    /// Had already ended (succeeded or failed): left as it is.
    Ended(State),
}

/// One done frame of a job still rendering: what its cache key is made of.
#[derive(Clone, Debug, PartialEq)]
pub struct PinnedFrame {
    pub bake: String,
    pub frame: u32,
    pub format: String,
    pub width: u32,
    pub height: u32,
}

/// The queue of record. Every method is one short transaction; `now` and lease ends are
/// nanoseconds since the epoch (callers pass `now_nanos()`, tests a clock of their own), so all
/// the processes sharing the records must keep their clocks within a small part of a lease.
pub trait Records: Send + Sync {
    /// Which implementation, for messages and metrics: `sqlite` or `postgres`.
    fn kind(&self) -> &'static str;

    /// How often a waiter looks again without a wake-up: long where this process makes every
    /// change (SQLite), short where other processes write too.
    fn poll_interval(&self) -> std::time::Duration;

    fn get(&self, id: &str) -> Result<Option<Record>, StoreError>;

    /// Records bake `id` queued unless it exists; queues a failed or canceled one again; withdraws
    /// the cancel request of a running one. Refused (`Full`, nothing changed) when it would be
    /// queued and `capacity` bakes are queued already. Returns the record as stored.
    fn submit(&self, id: &str, request: &str, capacity: u64) -> Result<(Record, Submitted), StoreError>;

    /// Queued bakes.
    fn queued(&self) -> Result<u64, StoreError>;

    /// A DELETE: a queued bake is canceled, a running one asked to stop. None: no such bake.
    fn cancel(&self, id: &str) -> Result<Option<Cancel>, StoreError>;

    /// A succeeded bake whose stored file is unreadable goes back to the queue; true if this call
    /// moved it (only one caller does).
    fn recompute(&self, id: &str) -> Result<bool, StoreError>;

    /// Records the plan a bake followed.
    fn set_plan(&self, id: &str, plan: &str) -> Result<(), StoreError>;

    /// Reaps expired leases (as `reap`), then claims the oldest queued bake for `owner` until
    /// `lease_until`.
    fn claim_bake(&self, owner: &str, now: i64, lease_until: i64) -> Result<Option<BakeClaim>, StoreError>;

    /// Renews the lease of a claimed bake and records its progress.
    fn renew_bake(&self, claim: &BakeClaim, lease_until: i64, done: u64, total: u64) -> Result<Renewal, StoreError>;

    /// Ends a claimed bake; None (nothing changed) if its lease was lost, else the state stored.
    fn finish_bake(&self, claim: &BakeClaim, outcome: &BakeOutcome) -> Result<Option<State>, StoreError>;

    /// Records a render-farm job and its frames (pending); true if new. Posted again, the job
    /// takes the new priority and its failed frames are pending again.
    fn insert_job(&self, job: &Job, frames: std::ops::RangeInclusive<u32>) -> Result<bool, StoreError>;

    fn job(&self, id: &str) -> Result<Option<Job>, StoreError>;

    /// The frames of a job with their states and errors, in order.
    fn job_frames(&self, id: &str) -> Result<Vec<(u32, FrameState, Option<String>)>, StoreError>;

    /// Bakes newest first (by when they were first submitted, then by id), those in `state` or
    /// all, `limit` of them after `before`: a `cursor` (the place where the previous page ended,
    /// whether or not that bake still exists) or a bake id (`UnknownBake` if there is none).
    fn bakes_page(&self, state: Option<State>, before: Option<&str>, limit: u32) -> Result<Vec<Record>, StoreError>;

    /// Jobs in the order they were accepted, `limit` of them after `after` (an id).
    fn jobs_page(&self, after: Option<&str>, limit: u32) -> Result<Vec<Job>, StoreError>;

    /// Reaps expired leases, fails the pending frames of jobs whose bake failed or was canceled,
    /// then claims the next pending frame whose bake succeeded (highest priority first, then
    /// oldest job, then frame order) for `owner` until `lease_until`.
    fn claim_frame(&self, owner: &str, now: i64, lease_until: i64) -> Result<Option<FrameClaim>, StoreError>;

    /// Ends a claimed frame as `state` (done, failed, or pending: its bake is being made again);
    /// false (nothing changed) if its lease was lost.
    fn finish_frame(&self, claim: &FrameClaim, state: FrameState, error: Option<&str>) -> Result<bool, StoreError>;

    /// Renews the lease of a claimed frame until `lease_until`; false if it was lost. (Renewals
    /// name the claims a worker knows it holds, never all of an owner's: a claim whose answer was
    /// lost, or a finish that could not be stored, is then left to expire instead of being held
    /// for ever.)
    fn renew_frame(&self, claim: &FrameClaim, lease_until: i64) -> Result<bool, StoreError>;

    /// Hands back every lease `owner` holds (a clean stop): its running bakes are queued again
    /// (canceled where a DELETE asked for it) and its running frames pending, no crash counted.
    fn release(&self, owner: &str) -> Result<(), StoreError>;

    /// Work whose lease ended before `now` goes back to the queue with its crash count up, or
    /// fails at `MAX_CRASHES`. `reap(i64::MAX)` expires every lease: a server alone on its
    /// records does so at start, for the runs a crash of its last life interrupted.
    fn reap(&self, now: i64) -> Result<(), StoreError>;

    /// Leases `owner` holds: (bakes, frames).
    fn leases(&self, owner: &str) -> Result<(u64, u64), StoreError>;

    /// Forgets the history older than `cutoff` that nothing needs: jobs with every frame done or
    /// failed (and their frames), Idempotency-Keys, and failed or canceled bakes no remaining job
    /// names. Succeeded bakes stay (they are what the cache serves) and so does anything queued
    /// or running.
    fn collect(&self, cutoff: i64) -> Result<Collected, StoreError>;

    /// Binds an Idempotency-Key to a request, or returns the request it is already bound to.
    fn idempotent(&self, key: &str, request: &str) -> Result<String, StoreError>;

    /// Bakes by state.
    fn counts(&self) -> Result<Vec<(String, u64)>, StoreError>;

    /// Job frames by state.
    fn job_frame_counts(&self) -> Result<Vec<(String, u64)>, StoreError>;

    /// The done frames of jobs still rendering (some frame pending or running): the job still
    /// needs them, so the frame cache keeps them.
    fn pinned_frames(&self) -> Result<Vec<PinnedFrame>, StoreError>;
}

#[cfg(test)]
pub(crate) mod conformance;
