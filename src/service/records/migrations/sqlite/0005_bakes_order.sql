-- Bakes newest first (the viewer's list, `GET /v1/bakes`), all of them or of one state.
CREATE INDEX IF NOT EXISTS bakes_by_created ON bakes (created, id);
CREATE INDEX IF NOT EXISTS bakes_by_state_created ON bakes (state, created, id);
