-- Jobs in claim order (priority first, then the oldest, then by id): a claim walks them from the
-- top and stops at the first with a claimable frame.
CREATE INDEX jobs_by_claim_order ON jobs (priority DESC, created, id);
