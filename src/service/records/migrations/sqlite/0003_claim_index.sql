-- A job's pending frames in frame order through one index: a claim walks the jobs, not their
-- frames (the index by state and job it replaces made a claim sort every pending frame).
DROP INDEX IF EXISTS job_frames_by_state;
CREATE INDEX job_frames_by_state ON job_frames (state, job, frame);
