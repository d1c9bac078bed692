-- Work is claimed under a lease (owner, lease_until) and counted by attempt; a running bake
-- carries its progress and a DELETE's request to stop it; frames count crashes as bakes do.
ALTER TABLE bakes ADD COLUMN attempt INTEGER NOT NULL DEFAULT 0;
ALTER TABLE bakes ADD COLUMN owner TEXT;
ALTER TABLE bakes ADD COLUMN lease_until INTEGER;
ALTER TABLE bakes ADD COLUMN cancel INTEGER NOT NULL DEFAULT 0;
ALTER TABLE bakes ADD COLUMN done INTEGER NOT NULL DEFAULT 0;
ALTER TABLE bakes ADD COLUMN total INTEGER NOT NULL DEFAULT 0;
ALTER TABLE job_frames ADD COLUMN attempt INTEGER NOT NULL DEFAULT 0;
ALTER TABLE job_frames ADD COLUMN owner TEXT;
ALTER TABLE job_frames ADD COLUMN lease_until INTEGER;
ALTER TABLE job_frames ADD COLUMN crashes INTEGER NOT NULL DEFAULT 0;
CREATE INDEX IF NOT EXISTS bakes_by_created ON bakes (state, created);
