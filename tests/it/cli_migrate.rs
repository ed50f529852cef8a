//! `squeezepose migrate` and the replicas that require the schema instead of migrating: on a
//! fresh database a store opened with `Migrations::Require` is refused with the versions it
//! lacks; after `migrate` (which is idempotent) it opens. On SQLite and on PostgreSQL
//! (`SQUEEZEPOSE_TEST_POSTGRES`; skipped loudly when unset).

use squeezepose_store::testsuite::TestDb;
use squeezepose_store::{ConnectRetry, Error, Migrations, Store, StoreConfig, both_backends};

use crate::common;
use common::ok;

both_backends! {
    a_replica_requires_the_schema_that_migrate_applies
        => a_replica_requires_the_schema_on_sqlite, a_replica_requires_the_schema_on_postgres;
}

async fn open_requiring(url: &str) -> Result<Store, Error> {
    Store::open(StoreConfig {
        migrations: Migrations::Require,
        connect_retry: ConnectRetry {
            max_attempts: Some(1),
            ..ConnectRetry::default()
        },
        ..StoreConfig::new(url)
    })
    .await
}

async fn a_replica_requires_the_schema_that_migrate_applies(db: &TestDb) {
    match open_requiring(&db.url).await {
        Err(Error::SchemaBehind(missing)) => {
            assert!(missing.len() >= 3 && missing[0] == 1, "{missing:?}");
        }
        other => panic!("a fresh database was accepted: {other:?}"),
    }
    for _ in 0..2 {
        let out = ok(&["migrate", "--database-url", &db.url]);
        let answer: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
        let applied: Vec<i64> = serde_json::from_value(answer["applied"].clone()).unwrap();
        assert!(applied.starts_with(&[1, 2, 3]), "{answer}");
        assert!(answer["database"].is_string(), "{answer}");
    }
    let store = open_requiring(&db.url).await.expect("the schema is there");
    assert!(store.applied_migrations().await.unwrap().len() >= 3);
}
