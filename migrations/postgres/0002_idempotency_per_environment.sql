-- Idempotency keys are unique per environment (issue 16): the column holds
-- "{environment id, or - for none}:{the client's key}", so one environment's key never
-- answers another environment's job. Existing keys are rewritten the same way; the store
-- strips the prefix when it reads a job.
UPDATE jobs
SET idempotency_key = COALESCE(CAST(environment_id AS TEXT), '-') || ':' || idempotency_key
WHERE idempotency_key IS NOT NULL;
