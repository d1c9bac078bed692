//! The state machine every `Records` implementation must follow: one suite, run against SQLite
//! always and against PostgreSQL where one is reachable (`conformance_suite!` makes a `#[test]`
//! per case for a backend).

use super::*;

const SECOND: i64 = 1_000_000_000;

fn job(id: &str, bake: &str, priority: i64) -> Job {
    Job { id: id.into(), bake: bake.into(), priority, format: "png".into(), width: 8, height: 8 }
}

/// Submits `id` and runs it to `outcome` (it must be the oldest queued bake).
fn run(db: &dyn Records, id: &str, outcome: BakeOutcome) -> Option<State> {
    db.submit(id, "{}", 100).unwrap();
    let t = now_nanos();
    let claim = db.claim_bake("setup", t, t + 60 * SECOND).unwrap().unwrap();
    assert_eq!(claim.id, id);
    db.finish_bake(&claim, &outcome).unwrap()
}

fn state(db: &dyn Records, id: &str) -> State {
    db.get(id).unwrap().unwrap().state
}

pub fn identical_submissions_share_one_record(db: &dyn Records) {
    let (r, s) = db.submit("a", r#"{"x":1}"#, 10).unwrap();
    assert_eq!((s, r.state, r.request.as_str(), r.attempt), (Submitted::Inserted, State::Queued, r#"{"x":1}"#, 0));
    let (r, s) = db.submit("a", r#"{"x":1}"#, 10).unwrap();
    assert_eq!((s, r.state), (Submitted::Existing, State::Queued));
    assert_eq!(db.queued().unwrap(), 1);
    assert_eq!(db.get("nothing").unwrap(), None);
}

pub fn a_full_queue_refuses_and_changes_nothing(db: &dyn Records) {
    assert_eq!(db.submit("a", "{}", 2).unwrap().1, Submitted::Inserted);
    assert_eq!(db.submit("b", "{}", 2).unwrap().1, Submitted::Inserted);
    assert_eq!(db.submit("c", "{}", 2).unwrap().1, Submitted::Full);
    assert_eq!(db.get("c").unwrap(), None, "a refused bake leaves nothing behind");
    // Already queued, it is no new place: not refused.
    assert_eq!(db.submit("a", "{}", 2).unwrap().1, Submitted::Existing);
    // Running bakes do not count.
    let t = now_nanos();
    db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    assert_eq!(db.submit("c", "{}", 2).unwrap().1, Submitted::Inserted);
    assert_eq!(db.queued().unwrap(), 2);
}

pub fn claims_come_oldest_first_and_count_attempts(db: &dyn Records) {
    for id in ["first", "second"] {
        db.submit(id, id, 10).unwrap();
    }
    let t = now_nanos();
    let a = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    let b = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    assert_eq!((a.id.as_str(), a.request.as_str(), a.attempt), ("first", "first", 1));
    assert_eq!((b.id.as_str(), b.attempt), ("second", 1));
    assert_eq!(db.claim_bake("w", t, t + SECOND).unwrap(), None);
    assert_eq!(db.leases("w").unwrap(), (2, 0));
    assert_eq!(db.leases("other").unwrap(), (0, 0));
    assert_eq!(state(db, "first"), State::Running);
}

pub fn only_the_claimed_attempt_may_finish(db: &dyn Records) {
    db.submit("a", "{}", 10).unwrap();
    let t = now_nanos();
    let claim = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    let stale = BakeClaim { attempt: claim.attempt + 1, ..claim.clone() };
    assert_eq!(db.finish_bake(&stale, &BakeOutcome::Succeeded { seconds: 1.0 }).unwrap(), None);
    assert_eq!(state(db, "a"), State::Running);
    assert_eq!(db.finish_bake(&claim, &BakeOutcome::Failed { error: "boom".into(), seconds: 2.0 }).unwrap(), Some(State::Failed));
    let r = db.get("a").unwrap().unwrap();
    assert_eq!((r.state, r.error.as_deref(), r.seconds), (State::Failed, Some("boom"), Some(2.0)));
    // Finished, it cannot be finished again.
    assert_eq!(db.finish_bake(&claim, &BakeOutcome::Succeeded { seconds: 1.0 }).unwrap(), None);
    // Asked for again, it is queued afresh.
    let (r, s) = db.submit("a", "{}", 10).unwrap();
    assert_eq!((s, r.state, r.error, r.seconds), (Submitted::Requeued, State::Queued, None, None));
}

pub fn an_expired_lease_goes_back_to_the_queue_and_its_late_completion_is_refused(db: &dyn Records) {
    db.submit("a", "{}", 10).unwrap();
    let t = now_nanos();
    let first = db.claim_bake("w1", t, t + 10 * SECOND).unwrap().unwrap();
    // Within the lease nobody else gets it.
    assert_eq!(db.claim_bake("w2", t + 5 * SECOND, t + 15 * SECOND).unwrap(), None);
    // Past it, the next claim reaps it and takes it as attempt 2.
    let second = db.claim_bake("w2", t + 20 * SECOND, t + 30 * SECOND).unwrap().unwrap();
    assert_eq!((second.id.as_str(), second.attempt), ("a", 2));
    assert_eq!(db.renew_bake(&first, t + 40 * SECOND, 1, 2).unwrap(), Renewal::Lost);
    assert_eq!(db.finish_bake(&first, &BakeOutcome::Succeeded { seconds: 1.0 }).unwrap(), None, "a late completion is refused");
    assert_eq!(db.renew_bake(&second, t + 40 * SECOND, 3, 4).unwrap(), Renewal::Held { cancel: false });
    let r = db.get("a").unwrap().unwrap();
    assert_eq!((r.state, r.done, r.total, r.attempt), (State::Running, 3, 4, 2));
    assert_eq!(db.finish_bake(&second, &BakeOutcome::Succeeded { seconds: 1.0 }).unwrap(), Some(State::Succeeded));
}

pub fn work_whose_worker_keeps_dying_fails_after_max_crashes(db: &dyn Records) {
    db.submit("a", "{}", 10).unwrap();
    let mut t = now_nanos();
    for crash in 1..=MAX_CRASHES {
        let claim = db.claim_bake("w", t, t + SECOND).unwrap();
        assert!(claim.is_some_and(|c| c.attempt == crash as i64), "crash {crash}");
        t += 2 * SECOND;
        db.reap(t).unwrap();
    }
    let r = db.get("a").unwrap().unwrap();
    assert_eq!(r.state, State::Failed);
    assert!(r.error.as_deref().unwrap().contains(&format!("{MAX_CRASHES} times in a row")), "{r:?}");
    assert_eq!(db.claim_bake("w", t, t + SECOND).unwrap(), None);
    // A run that ends starts the count again; a clean stop neither counts nor resets it.
    db.submit("a", "{}", 10).unwrap();
    for _ in 1..MAX_CRASHES {
        db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
        t += 2 * SECOND;
        db.reap(t).unwrap();
    }
    let claim = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    assert_eq!(db.finish_bake(&claim, &BakeOutcome::Stopped { seconds: 0.0 }).unwrap(), Some(State::Queued));
    db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    t += 2 * SECOND;
    db.reap(t).unwrap();
    assert_eq!(state(db, "a"), State::Failed, "the clean stop kept the count");
    db.submit("a", "{}", 10).unwrap();
    let claim = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    db.finish_bake(&claim, &BakeOutcome::Failed { error: "x".into(), seconds: 0.0 }).unwrap();
    db.submit("a", "{}", 10).unwrap();
    for _ in 1..MAX_CRASHES {
        db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
        t += 2 * SECOND;
        db.reap(t).unwrap();
    }
    assert_eq!(state(db, "a"), State::Queued, "asked for again, it starts the count again");
}

pub fn renewed_leases_are_kept_and_released_ones_count_no_crash(db: &dyn Records) {
    let t = now_nanos();
    run(db, "b", BakeOutcome::Succeeded { seconds: 1.0 });
    db.submit("a", "{}", 10).unwrap();
    db.insert_job(&job("j", "b", 0), 0..=1).unwrap();
    let bake = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    let frame = db.claim_frame("w", t, t + SECOND).unwrap().unwrap();
    assert_eq!(db.leases("w").unwrap(), (1, 1));
    assert_eq!(db.renew_bake(&bake, t + 100 * SECOND, 0, 0).unwrap(), Renewal::Held { cancel: false });
    assert!(db.renew_frame(&frame, t + 100 * SECOND).unwrap());
    assert_eq!(db.claim_bake("w2", t + 50 * SECOND, t + 60 * SECOND).unwrap(), None);
    let other = db.claim_frame("w2", t + 50 * SECOND, t + 60 * SECOND).unwrap().unwrap();
    assert_eq!(other.frame, 1, "frame 0 is still w's");
    db.release("w").unwrap();
    assert_eq!(db.leases("w").unwrap(), (0, 0));
    assert_eq!(state(db, "a"), State::Queued);
    assert_eq!(db.job_frames("j").unwrap()[0].1, FrameState::Pending);
    assert!(!db.finish_frame(&frame, FrameState::Done, None).unwrap(), "a released frame is no longer w's to finish");
    assert!(!db.renew_frame(&frame, t + 300 * SECOND).unwrap(), "nor to renew");
    assert_eq!(db.finish_bake(&bake, &BakeOutcome::Succeeded { seconds: 1.0 }).unwrap(), None);
    // Released, it took no crash: MAX_CRASHES expiries are still needed to fail it.
    let mut t = t + 200 * SECOND;
    for _ in 0..MAX_CRASHES - 1 {
        db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
        t += 2 * SECOND;
        db.reap(t).unwrap();
    }
    assert_eq!(state(db, "a"), State::Queued);
}

pub fn a_delete_cancels_a_queued_bake_and_stops_a_running_one(db: &dyn Records) {
    assert_eq!(db.cancel("none").unwrap(), None);
    db.submit("a", "{}", 10).unwrap();
    assert_eq!(db.cancel("a").unwrap(), Some(Cancel::Canceled));
    assert_eq!(state(db, "a"), State::Canceled);
    assert_eq!(db.queued().unwrap(), 0);
    assert_eq!(db.claim_bake("w", now_nanos(), now_nanos() + SECOND).unwrap(), None);
    // Asked for again, it runs; a DELETE then asks its worker to stop, and it ends canceled.
    assert_eq!(db.submit("a", "{}", 10).unwrap().1, Submitted::Requeued);
    let t = now_nanos();
    let claim = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    assert_eq!(db.cancel("a").unwrap(), Some(Cancel::Stopping));
    assert_eq!(db.renew_bake(&claim, t + SECOND, 0, 0).unwrap(), Renewal::Held { cancel: true });
    assert_eq!(db.finish_bake(&claim, &BakeOutcome::Stopped { seconds: 0.5 }).unwrap(), Some(State::Canceled));
    // Deleted and at once asked for again while it stops: it ends queued, to run again.
    db.submit("a", "{}", 10).unwrap();
    let claim = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    db.cancel("a").unwrap();
    assert_eq!(db.submit("a", "{}", 10).unwrap().1, Submitted::Existing);
    assert_eq!(db.renew_bake(&claim, t + SECOND, 0, 0).unwrap(), Renewal::Held { cancel: false });
    assert_eq!(db.finish_bake(&claim, &BakeOutcome::Stopped { seconds: 0.5 }).unwrap(), Some(State::Queued));
    // A bake that ended is left as it is.
    let claim = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    db.finish_bake(&claim, &BakeOutcome::Succeeded { seconds: 1.0 }).unwrap();
    assert_eq!(db.cancel("a").unwrap(), Some(Cancel::Ended(State::Succeeded)));
    assert_eq!(state(db, "a"), State::Succeeded);
}

pub fn an_unreadable_bake_is_recomputed_once(db: &dyn Records) {
    run(db, "a", BakeOutcome::Succeeded { seconds: 1.0 });
    assert!(!db.recompute("missing").unwrap());
    assert!(db.recompute("a").unwrap());
    assert!(!db.recompute("a").unwrap(), "only one caller moves it");
    assert_eq!(state(db, "a"), State::Queued);
}

pub fn job_frames_come_highest_priority_first_then_oldest_job_then_frame_order(db: &dyn Records) {
    run(db, "b", BakeOutcome::Succeeded { seconds: 1.0 });
    // Submitted low, high, then another high: the two high jobs first (older first), each in
    // frame order, then the low one.
    assert!(db.insert_job(&job("low", "b", 0), 0..=1).unwrap());
    db.insert_job(&job("high", "b", 5), 3..=4).unwrap();
    db.insert_job(&job("high2", "b", 5), 0..=0).unwrap();
    let mut order = Vec::new();
    let t = now_nanos();
    while let Some(c) = db.claim_frame("w", t, t + SECOND).unwrap() {
        assert_eq!(c.attempt, 1);
        assert!(db.finish_frame(&c, FrameState::Done, None).unwrap());
        order.push(format!("{}:{}", c.job.id, c.frame));
    }
    assert_eq!(order, ["high:3", "high:4", "high2:0", "low:0", "low:1"]);
    assert_eq!(db.job("high").unwrap(), Some(job("high", "b", 5)));
    assert_eq!(db.job_frames("low").unwrap(), vec![(0, FrameState::Done, None), (1, FrameState::Done, None)]);
    let page: Vec<String> = db.jobs_page(None, 2).unwrap().into_iter().map(|j| j.id).collect();
    assert_eq!(page, ["low", "high"]);
    let page: Vec<String> = db.jobs_page(Some("high"), 5).unwrap().into_iter().map(|j| j.id).collect();
    assert_eq!(page, ["high2"]);
    assert!(matches!(db.jobs_page(Some("nope"), 5), Err(StoreError::UnknownJob(_))));
}

pub fn frames_wait_for_their_bake_and_fail_with_it(db: &dyn Records) {
    db.submit("slow", "{}", 10).unwrap();
    db.insert_job(&job("j", "slow", 0), 0..=1).unwrap();
    let t = now_nanos();
    assert_eq!(db.claim_frame("w", t, t + SECOND).unwrap(), None, "its bake is not done");
    let claim = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    db.finish_bake(&claim, &BakeOutcome::Failed { error: "no".into(), seconds: 1.0 }).unwrap();
    assert_eq!(db.claim_frame("w", t, t + SECOND).unwrap(), None);
    let frames = db.job_frames("j").unwrap();
    assert!(frames.iter().all(|f| f.1 == FrameState::Failed && f.2.as_deref() == Some("the bake did not succeed")), "{frames:?}");
    // The job posted again after its bake is asked for again: its frames render.
    db.submit("slow", "{}", 10).unwrap();
    assert!(!db.insert_job(&job("j", "slow", 7), 0..=1).unwrap());
    assert_eq!(db.job("j").unwrap().unwrap().priority, 7);
    let claim = db.claim_bake("w", t, t + SECOND).unwrap().unwrap();
    db.finish_bake(&claim, &BakeOutcome::Succeeded { seconds: 1.0 }).unwrap();
    assert_eq!(db.claim_frame("w", t, t + SECOND).unwrap().map(|c| c.frame), Some(0));
}

pub fn a_frame_lease_expires_like_a_bake_lease(db: &dyn Records) {
    run(db, "b", BakeOutcome::Succeeded { seconds: 1.0 });
    db.insert_job(&job("j", "b", 0), 0..=0).unwrap();
    let mut t = now_nanos();
    let first = db.claim_frame("w1", t, t + SECOND).unwrap().unwrap();
    t += 2 * SECOND;
    let second = db.claim_frame("w2", t, t + SECOND).unwrap().unwrap();
    assert_eq!((second.frame, second.attempt), (0, 2));
    assert!(!db.finish_frame(&first, FrameState::Done, None).unwrap(), "a late completion is refused");
    assert_eq!(db.job_frames("j").unwrap()[0].1, FrameState::Running);
    // A pending finish (its bake is being made again) puts it back to be claimed again.
    assert!(db.finish_frame(&second, FrameState::Pending, None).unwrap());
    for crash in 1..=MAX_CRASHES {
        assert!(db.claim_frame("w", t, t + SECOND).unwrap().is_some(), "crash {crash}");
        t += 2 * SECOND;
        db.reap(t).unwrap();
    }
    let (_, st, error) = db.job_frames("j").unwrap().remove(0);
    assert_eq!(st, FrameState::Failed);
    assert!(error.unwrap().contains(&format!("{MAX_CRASHES} times in a row")));
}

pub fn reaping_at_the_end_of_time_expires_every_lease(db: &dyn Records) {
    run(db, "b", BakeOutcome::Succeeded { seconds: 1.0 });
    db.submit("a", "{}", 10).unwrap();
    db.insert_job(&job("j", "b", 0), 0..=0).unwrap();
    let t = now_nanos();
    db.claim_bake("w", t, t + 3600 * SECOND).unwrap().unwrap();
    db.claim_frame("w", t, t + 3600 * SECOND).unwrap().unwrap();
    db.reap(i64::MAX).unwrap();
    assert_eq!(db.leases("w").unwrap(), (0, 0));
    assert_eq!(state(db, "a"), State::Queued);
    assert_eq!(db.job_frames("j").unwrap()[0].1, FrameState::Pending);
    assert_eq!(db.counts().unwrap().into_iter().collect::<std::collections::BTreeMap<_, _>>(), [("queued".to_string(), 1), ("succeeded".to_string(), 1)].into());
    assert_eq!(db.job_frame_counts().unwrap(), vec![("pending".to_string(), 1)]);
}

pub fn pinned_frames_are_the_done_frames_of_unfinished_jobs(db: &dyn Records) {
    run(db, "b", BakeOutcome::Succeeded { seconds: 1.0 });
    db.insert_job(&job("j", "b", 0), 0..=1).unwrap();
    let t = now_nanos();
    let c = db.claim_frame("w", t, t + SECOND).unwrap().unwrap();
    db.finish_frame(&c, FrameState::Done, None).unwrap();
    assert_eq!(db.pinned_frames().unwrap(), vec![PinnedFrame { bake: "b".into(), frame: 0, format: "png".into(), width: 8, height: 8 }]);
    let c = db.claim_frame("w", t, t + SECOND).unwrap().unwrap();
    db.finish_frame(&c, FrameState::Failed, Some("x")).unwrap();
    assert!(db.pinned_frames().unwrap().is_empty());
}

pub fn collection_forgets_old_finished_history_and_keeps_what_is_needed(db: &dyn Records) {
    run(db, "ok", BakeOutcome::Succeeded { seconds: 1.0 });
    run(db, "bad", BakeOutcome::Failed { error: "x".into(), seconds: 1.0 });
    db.submit("gone", "{}", 10).unwrap();
    db.cancel("gone").unwrap();
    db.submit("wait", "{}", 10).unwrap();
    db.insert_job(&job("old-done", "ok", 0), 0..=1).unwrap();
    db.insert_job(&job("old-active", "ok", 0), 0..=1).unwrap();
    db.insert_job(&job("old-failed", "bad", 0), 0..=0).unwrap();
    let t = now_nanos();
    // old-failed's frame fails with its bake; old-done's both end, old-active's first.
    let mut claims = Vec::new();
    while let Some(c) = db.claim_frame("w", t, t + SECOND).unwrap() {
        claims.push(c);
    }
    for c in &claims {
        if !(c.job.id == "old-active" && c.frame == 1) {
            db.finish_frame(c, if c.frame == 1 { FrameState::Failed } else { FrameState::Done }, None).unwrap();
        }
    }
    db.idempotent("old-key", "ok").unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2));
    let cutoff = now_nanos();
    std::thread::sleep(std::time::Duration::from_millis(2));
    db.insert_job(&job("new-done", "ok", 0), 0..=0).unwrap();
    let c = db.claim_frame("w", t, t + SECOND).unwrap().unwrap();
    db.finish_frame(&c, FrameState::Done, None).unwrap();
    db.idempotent("new-key", "ok").unwrap();
    let c = db.collect(cutoff).unwrap();
    assert_eq!(c, Collected { jobs: 2, frames: 3, keys: 1, bakes: 2 });
    assert!(db.job("old-done").unwrap().is_none() && db.job("old-failed").unwrap().is_none());
    assert!(db.job("old-active").unwrap().is_some() && db.job("new-done").unwrap().is_some());
    assert_eq!(db.job_frames("old-active").unwrap().len(), 2);
    // The succeeded bake (the cache's value) and the queued one stay; the failed and the
    // canceled ones, named by no job now, go.
    let left: Vec<&str> = ["ok", "bad", "gone", "wait"].into_iter().filter(|id| db.get(id).unwrap().is_some()).collect();
    assert_eq!(left, ["ok", "wait"]);
    assert_eq!(db.idempotent("old-key", "other").unwrap(), "other", "an old key is free again");
    assert_eq!(db.idempotent("new-key", "other").unwrap(), "ok");
    assert_eq!(db.collect(cutoff).unwrap(), Collected::default());
}

pub fn bakes_page_newest_first_of_one_state_or_all(db: &dyn Records) {
    run(db, "a", BakeOutcome::Succeeded { seconds: 1.0 });
    for id in ["b", "c", "d"] {
        db.submit(id, "{}", 100).unwrap();
    }
    let ids = |state: Option<State>, before: Option<&str>, limit: u32| -> Vec<String> { db.bakes_page(state, before, limit).unwrap().into_iter().map(|r| r.id).collect() };
    assert_eq!(ids(None, None, 2), ["d", "c"]);
    assert_eq!(ids(None, Some("c"), 5), ["b", "a"]);
    assert_eq!(ids(None, Some("a"), 5), Vec::<String>::new());
    assert_eq!(ids(Some(State::Succeeded), None, 5), ["a"]);
    assert_eq!(ids(Some(State::Queued), Some("d"), 5), ["c", "b"]);
    assert_eq!(ids(Some(State::Failed), None, 5), Vec::<String>::new());
    let page = db.bakes_page(None, None, 1).unwrap();
    assert_eq!(page[0], db.get("d").unwrap().unwrap(), "whole records");
    assert!(matches!(db.bakes_page(None, Some("nope"), 5), Err(StoreError::UnknownBake(_))));
    // A page's cursor names its place, not its bake: it holds after that bake is collected.
    let first = db.bakes_page(None, None, 2).unwrap();
    let cursor = super::cursor(first.last().unwrap());
    assert_eq!(super::parse_cursor(&cursor), Some((first[1].created, "c".to_string())));
    assert!(first[0].created > 0 && first[0].created >= first[1].created, "{first:?}");
    db.cancel("c").unwrap();
    db.collect(i64::MAX).unwrap();
    assert_eq!(db.get("c").unwrap(), None, "collected");
    assert_eq!(ids(None, Some(&cursor), 5), ["b", "a"]);
    assert_eq!(ids(Some(State::Queued), Some(&cursor), 5), ["b"]);
    assert!(matches!(db.bakes_page(None, Some("c"), 5), Err(StoreError::UnknownBake(_))), "the id alone is gone");
    // Bakes submitted in the same nanosecond are ordered by id: a cursor at b's time with a
    // greater id still lists b, with a smaller one it does not.
    let b = db.get("b").unwrap().unwrap().created;
    assert_eq!(ids(None, Some(&format!("{b}.zzz")), 5), ["b", "a"]);
    assert_eq!(ids(None, Some(&format!("{b}.a")), 5), ["a"]);
    // Not cursors (taken as ids): no digits, no id, a sign.
    for s in ["x.c", ".c", "12.", "-5.c", "12"] {
        assert_eq!(super::parse_cursor(s), None, "{s}");
    }
}

pub fn the_plan_is_recorded(db: &dyn Records) {
    db.submit("a", "{}", 10).unwrap();
    db.set_plan("a", "[1]").unwrap();
    assert_eq!(db.get("a").unwrap().unwrap().plan.as_deref(), Some("[1]"));
}

/// `#[test]`s of every case above for the records `$open()` makes: `(guard, records)`, the guard
/// kept alive for the test (a directory, a database to drop), or None to skip with a message.
macro_rules! conformance_suite {
    ($open:expr) => {
        $crate::service::records::conformance::conformance_suite!(@cases $open;
            identical_submissions_share_one_record,
            a_full_queue_refuses_and_changes_nothing,
            claims_come_oldest_first_and_count_attempts,
            only_the_claimed_attempt_may_finish,
            an_expired_lease_goes_back_to_the_queue_and_its_late_completion_is_refused,
            work_whose_worker_keeps_dying_fails_after_max_crashes,
            renewed_leases_are_kept_and_released_ones_count_no_crash,
            a_delete_cancels_a_queued_bake_and_stops_a_running_one,
            an_unreadable_bake_is_recomputed_once,
            job_frames_come_highest_priority_first_then_oldest_job_then_frame_order,
            frames_wait_for_their_bake_and_fail_with_it,
            a_frame_lease_expires_like_a_bake_lease,
            reaping_at_the_end_of_time_expires_every_lease,
            pinned_frames_are_the_done_frames_of_unfinished_jobs,
            collection_forgets_old_finished_history_and_keeps_what_is_needed,
            the_plan_is_recorded,
            bakes_page_newest_first_of_one_state_or_all,
        );
    };
    (@cases $open:expr; $($case:ident),* $(,)?) => {
        $(
            #[test]
            fn $case() {
                let open: &dyn Fn() -> Option<(Box<dyn std::any::Any>, Box<dyn $crate::service::records::Records>)> = &$open;
                let Some((_guard, db)) = open() else { return };
                $crate::service::records::conformance::$case(&*db);
            }
        )*
    };
}
pub(crate) use conformance_suite;
