-- squeezepose schema, SQLite dialect. Times are epoch milliseconds, ids 64-bit integers, JSON is TEXT.
-- Keep in step with ../postgres/0001_init.sql: the same tables, columns and constraints.

CREATE TABLE environments (
    id              INTEGER PRIMARY KEY,
    name            TEXT    NOT NULL UNIQUE,
    description     TEXT    NOT NULL DEFAULT '',
    camera          TEXT,                -- JSON camera intrinsics
    geodetic_origin TEXT,                -- JSON {"lat","lon","height"} (WGS84)
    extent          TEXT,                -- JSON bounding box in world metres
    created_at      INTEGER NOT NULL,
    updated_at      INTEGER NOT NULL
);

CREATE TABLE images (
    id              INTEGER PRIMARY KEY,
    environment_id  INTEGER NOT NULL REFERENCES environments (id) ON DELETE CASCADE,
    name            TEXT    NOT NULL,
    split           TEXT    NOT NULL CHECK (split IN ('train', 'val', 'test')),
    source          TEXT    NOT NULL CHECK (source IN ('real', 'rendered')),
    pose            TEXT    NOT NULL,    -- JSON pose (camera-to-world)
    camera          TEXT,                -- JSON intrinsics when they differ from the environment's
    blob_key        TEXT    NOT NULL,
    produced_by_job INTEGER,             -- the render job that made it, for idempotent re-runs
    created_at      INTEGER NOT NULL,
    UNIQUE (environment_id, name),
    CHECK (NOT (source = 'rendered' AND split = 'test'))
);
CREATE INDEX images_by_env_split ON images (environment_id, split, id);
CREATE INDEX images_by_job ON images (produced_by_job);

CREATE TABLE scenes (
    id              INTEGER PRIMARY KEY,
    environment_id  INTEGER NOT NULL REFERENCES environments (id) ON DELETE CASCADE,
    blob_key        TEXT    NOT NULL,
    format          TEXT    NOT NULL CHECK (format IN ('obj', 'gltf', 'glb', 'ply', 'zip')),
    created_at      INTEGER NOT NULL
);
CREATE INDEX scenes_by_env ON scenes (environment_id, id);

CREATE TABLE jobs (
    id               INTEGER PRIMARY KEY,
    kind             TEXT    NOT NULL CHECK (kind IN ('render', 'train', 'evaluate', 'retrain')),
    environment_id   INTEGER REFERENCES environments (id) ON DELETE CASCADE,
    status           TEXT    NOT NULL
        CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled', 'dead')),
    priority         INTEGER NOT NULL DEFAULT 0,
    payload          TEXT    NOT NULL,
    attempts         INTEGER NOT NULL DEFAULT 0,
    max_attempts     INTEGER NOT NULL CHECK (max_attempts >= 1),
    run_after        INTEGER NOT NULL,
    lease_owner      TEXT,
    lease_expires_at INTEGER,
    heartbeat_at     INTEGER,
    progress         REAL    NOT NULL DEFAULT 0,
    progress_message TEXT,
    result           TEXT,
    error            TEXT,
    idempotency_key  TEXT    UNIQUE,
    parent_id        INTEGER REFERENCES jobs (id) ON DELETE CASCADE,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    created_at       INTEGER NOT NULL,
    updated_at       INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER
);
-- The claim query walks this in order: queued jobs of a kind by priority (highest first), then age.
CREATE INDEX jobs_claimable ON jobs (kind, priority DESC, run_after, id) WHERE status = 'queued';
-- The same order across kinds, for workers that claim several kinds at once.
CREATE INDEX jobs_claimable_any_kind ON jobs (priority DESC, run_after, id) WHERE status = 'queued';
CREATE INDEX jobs_leases ON jobs (status, lease_expires_at);
CREATE INDEX jobs_by_parent ON jobs (parent_id);
CREATE INDEX jobs_by_env ON jobs (environment_id, id);

CREATE TABLE models (
    id              INTEGER PRIMARY KEY,
    environment_id  INTEGER NOT NULL REFERENCES environments (id) ON DELETE CASCADE,
    version         INTEGER NOT NULL,
    blob_key        TEXT    NOT NULL,
    metrics         TEXT    NOT NULL DEFAULT '{}',
    status          TEXT    NOT NULL CHECK (status IN ('candidate', 'active', 'retired')),
    trained_by_job  INTEGER UNIQUE REFERENCES jobs (id) ON DELETE SET NULL,
    created_at      INTEGER NOT NULL,
    activated_at    INTEGER,
    UNIQUE (environment_id, version)
);
CREATE UNIQUE INDEX models_one_active_per_env ON models (environment_id) WHERE status = 'active';

CREATE TABLE api_keys (
    id              INTEGER PRIMARY KEY,
    prefix          TEXT    NOT NULL UNIQUE,   -- the public part of the key, for lookup
    hash            TEXT    NOT NULL,          -- hex SHA-256 of the whole key
    role            TEXT    NOT NULL CHECK (role IN ('reader', 'operator', 'admin')),
    environment_id  INTEGER REFERENCES environments (id) ON DELETE CASCADE,
    label           TEXT    NOT NULL DEFAULT '',
    created_at      INTEGER NOT NULL,
    last_used_at    INTEGER,
    revoked_at      INTEGER
);

CREATE TABLE audit_log (
    id              INTEGER PRIMARY KEY,
    at              INTEGER NOT NULL,
    actor           TEXT    NOT NULL,          -- api key prefix, "cli", or a worker id
    action          TEXT    NOT NULL,          -- e.g. "environment.create", "model.activate"
    target          TEXT    NOT NULL DEFAULT '',
    details         TEXT    NOT NULL DEFAULT '{}'
);
CREATE INDEX audit_log_by_at ON audit_log (at, id);
