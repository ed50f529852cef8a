-- Blobs an upload writes before the transaction that references them (issue 16): an import
-- stages its keys first, writes the blobs, commits its rows, then unstages. A process killed in
-- between leaves staged keys behind; at start the store deletes the blobs of stale batches
-- that nothing references.
CREATE TABLE staged_blobs (
    batch TEXT NOT NULL,
    blob_key TEXT NOT NULL,
    staged_at BIGINT NOT NULL
);
CREATE INDEX staged_blobs_batch ON staged_blobs (batch);
CREATE INDEX staged_blobs_key ON staged_blobs (blob_key);
