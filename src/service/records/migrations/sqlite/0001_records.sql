-- The records of the first service (bakes, jobs and their frames, Idempotency-Keys).
-- Databases made before versioned migrations have these tables already, some without the
-- later columns (plan, crashes, idempotency.created): the migrator adds those first.
CREATE TABLE IF NOT EXISTS bakes (
    id TEXT PRIMARY KEY,
    request TEXT NOT NULL,
    state TEXT NOT NULL,
    error TEXT,
    seconds REAL,
    created INTEGER NOT NULL,
    plan TEXT,
    crashes INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    bake TEXT NOT NULL,
    priority INTEGER NOT NULL,
    format TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    created INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS job_frames (
    job TEXT NOT NULL,
    frame INTEGER NOT NULL,
    state TEXT NOT NULL,
    error TEXT,
    PRIMARY KEY (job, frame)
);
CREATE TABLE IF NOT EXISTS idempotency (
    key TEXT PRIMARY KEY,
    id TEXT NOT NULL,
    created INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS job_frames_by_state ON job_frames (state, job);
CREATE INDEX IF NOT EXISTS bakes_by_state ON bakes (state);
CREATE INDEX IF NOT EXISTS jobs_by_bake ON jobs (bake);
