-- The records of the service on PostgreSQL: the SQLite schema with its leases (sqlite/0001 and
-- 0002 together). Times are nanoseconds since the epoch.
CREATE TABLE bakes (
    id TEXT PRIMARY KEY,
    request TEXT NOT NULL,
    state TEXT NOT NULL,
    error TEXT,
    seconds DOUBLE PRECISION,
    created BIGINT NOT NULL,
    plan TEXT,
    crashes INTEGER NOT NULL DEFAULT 0,
    attempt BIGINT NOT NULL DEFAULT 0,
    owner TEXT,
    lease_until BIGINT,
    cancel BOOLEAN NOT NULL DEFAULT FALSE,
    done BIGINT NOT NULL DEFAULT 0,
    total BIGINT NOT NULL DEFAULT 0
);
CREATE TABLE jobs (
    id TEXT PRIMARY KEY,
    bake TEXT NOT NULL,
    priority BIGINT NOT NULL,
    format TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    created BIGINT NOT NULL
);
CREATE TABLE job_frames (
    job TEXT NOT NULL,
    frame BIGINT NOT NULL,
    state TEXT NOT NULL,
    error TEXT,
    attempt BIGINT NOT NULL DEFAULT 0,
    owner TEXT,
    lease_until BIGINT,
    crashes INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (job, frame)
);
CREATE TABLE idempotency (
    key TEXT PRIMARY KEY,
    id TEXT NOT NULL,
    created BIGINT NOT NULL
);
CREATE INDEX job_frames_by_state ON job_frames (state, job);
CREATE INDEX bakes_by_state ON bakes (state, created);
CREATE INDEX jobs_by_bake ON jobs (bake);
CREATE INDEX jobs_by_created ON jobs (created, id);
