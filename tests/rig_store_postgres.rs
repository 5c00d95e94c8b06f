//! The PostgreSQL rig store against a real PostgreSQL server
//! (`scripts/setup-postgres.sh`, started by `scripts/test.sh`): the same answers
//! as the file store, two replicas on one database, an outage and the recovery,
//! the schema migration, and the migration of a file store into it.

mod common;

use std::time::{Duration, Instant};

use common::postgres::{admin_url, execute, Proxy, TestDatabase};
use serde_json::json;
use upose3d::camera::CameraSpec;
use upose3d::rigs::{
    migrate_files_to, FileRigStore, MigrationOutcome, PostgresRigStore, RigError, RigStore,
    MAX_KEPT_VERSIONS, POSTGRES_OPERATION_TIMEOUT,
};

/// Two cameras; `x` tells rigs (and writes) apart.
fn cameras(x: f64) -> Vec<CameraSpec> {
    let camera = |name: &str, ry: f64| {
        serde_json::from_value(json!({"name": name, "width": 640, "height": 480,
            "K": [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]],
            "rvec": [0.0, ry, 0.0], "t": [x, 0.0, 3.0]}))
        .expect("camera")
    };
    vec![camera("a", 0.0), camera("b", 0.3)]
}

async fn postgres_store(url: &str) -> RigStore {
    let store = PostgresRigStore::connect(url).expect("store");
    store.ensure_schema().await.expect("schema");
    RigStore::Postgres(std::sync::Arc::new(store))
}

/// One line per call of a fixed sequence: what each answered.
async fn outcomes(store: &RigStore) -> Vec<String> {
    let mut lines = Vec::new();
    let mut log = |call: &str, answer: String| lines.push(format!("{call}: {answer}"));
    let rig = |r: Result<upose3d::rigs::Rig, RigError>| match r {
        Ok(rig) => format!("v{} t={}", rig.version, rig.cameras[0].translation[0]),
        Err(e) => format!("error {e}"),
    };
    let put = |r: Result<(upose3d::rigs::Rig, bool), RigError>| match r {
        Ok((rig, created)) => format!("v{} created={created}", rig.version),
        Err(e) => format!("error {e}"),
    };
    log(
        "put lab 1",
        put(store.put_version("lab", cameras(1.0)).await),
    );
    log(
        "put lab 2",
        put(store.put_version("lab", cameras(2.0)).await),
    );
    log(
        "put stage",
        put(store.put_version("stage", cameras(9.0)).await),
    );
    log("get lab", rig(store.get_rig("lab").await));
    log("get lab v1", rig(store.get_version("lab", 1).await));
    log("get lab v2", rig(store.get_version("lab", 2).await));
    log("get lab v3", rig(store.get_version("lab", 3).await));
    log("get lab v0", rig(store.get_version("lab", 0).await));
    log("get nobody", rig(store.get_rig("nobody").await));
    log("get ../etc", rig(store.get_rig("../etc").await));
    log(
        "put ../etc",
        put(store.put_version("../etc", cameras(1.0)).await),
    );
    log(
        "put no cameras",
        put(store.put_version("empty", Vec::new()).await),
    );
    let mut twin = cameras(1.0);
    twin[1].name = "a".into();
    log(
        "put twin names",
        put(store.put_version("twins", twin).await),
    );
    let listed: Vec<String> = store
        .list()
        .await
        .expect("list")
        .iter()
        .map(|r| format!("{}@{}", r.id, r.version))
        .collect();
    log("list", listed.join(","));
    log(
        "delete lab",
        format!("{:?}", store.delete("lab").await.map_err(|e| e.to_string())),
    );
    log(
        "delete lab again",
        format!("{:?}", store.delete("lab").await.map_err(|e| e.to_string())),
    );
    log(
        "get lab v1 after delete",
        rig(store.get_version("lab", 1).await),
    );
    log(
        "put lab after delete",
        put(store.put_version("lab", cameras(5.0)).await),
    );
    log("get lab v1 again", rig(store.get_version("lab", 1).await));
    lines
}

#[tokio::test]
async fn the_postgres_store_answers_every_call_as_the_file_store_does() {
    let Some(admin) = admin_url() else { return };
    let database = TestDatabase::create(&admin).await;
    let folder = tempfile::tempdir().expect("dir");
    let files = outcomes(&RigStore::open_files(folder.path()).expect("files")).await;
    let postgres = outcomes(&postgres_store(&database.url).await).await;
    assert_eq!(files, postgres);
    // And the answers are the right ones, not merely the same.
    assert_eq!(files[1], "put lab 2: v2 created=false");
    assert_eq!(files[4], "get lab v1: v1 t=1");
    assert!(files[6].contains("has no version 3"), "{}", files[6]);
    assert!(files[9].contains("invalid rig id"), "{}", files[9]);
    assert_eq!(files[13], "list: lab@2,stage@1");
    assert!(files[15].contains("no rig `lab`"), "{}", files[15]);
    assert_eq!(files[17], "put lab after delete: v1 created=true");
    assert!(
        files[18].contains("v1 t=5"),
        "the old history went with the delete"
    );
}

#[tokio::test]
async fn two_replicas_read_each_others_writes_and_concurrent_writes_lose_none() {
    let Some(admin) = admin_url() else { return };
    let database = TestDatabase::create(&admin).await;
    let a = postgres_store(&database.url).await;
    let b = postgres_store(&database.url).await;
    a.put_version("studio", cameras(0.0)).await.expect("first");
    assert_eq!(b.get_rig("studio").await.expect("read on b").version, 1);

    const WRITES: usize = 20;
    let writer = |store: RigStore, replica: usize| {
        tokio::spawn(async move {
            for i in 0..WRITES {
                let x = (replica * 1000 + i + 1) as f64;
                store
                    .put_version("studio", cameras(x))
                    .await
                    .expect("write");
            }
        })
    };
    let (ra, rb) = tokio::join!(writer(a.clone(), 1), writer(b.clone(), 2));
    ra.expect("a");
    rb.expect("b");
    let current = a.get_rig("studio").await.expect("current");
    assert_eq!(current.version, 1 + 2 * WRITES as u64);
    let mut seen = Vec::new();
    for version in 1..=current.version {
        let rig = b.get_version("studio", version).await.expect("kept");
        assert_eq!(rig.version, version);
        seen.push(rig.cameras[0].translation[0] as usize);
    }
    seen.sort_unstable();
    let mut expected: Vec<usize> = (0..=2)
        .flat_map(|r| (1..=WRITES).map(move |i| if r == 0 { 0 } else { r * 1000 + i }))
        .collect();
    expected.dedup();
    expected.sort_unstable();
    assert_eq!(seen, expected, "every write is exactly one version");
}

#[tokio::test]
async fn an_outage_answers_unavailable_in_bounded_time_and_the_store_recovers() {
    let Some(admin) = admin_url() else { return };
    let database = TestDatabase::create(&admin).await;
    let proxy = Proxy::start(&database.url).await;
    let store = postgres_store(&database.url_through(&proxy)).await;
    store.put_version("lab", cameras(1.0)).await.expect("v1");
    store.check_ready().await.expect("ready");

    proxy.cut();
    let started = Instant::now();
    let read = store.get_rig("lab").await;
    assert!(
        matches!(read, Err(RigError::Unavailable { .. })),
        "{read:?}"
    );
    let write = store.put_version("lab", cameras(2.0)).await;
    assert!(
        matches!(write, Err(RigError::Unavailable { .. })),
        "{write:?}"
    );
    assert!(store.check_ready().await.is_err());
    let list = store.list().await;
    assert!(
        matches!(list, Err(RigError::Unavailable { .. })),
        "{list:?}"
    );
    assert!(
        started.elapsed() < 4 * POSTGRES_OPERATION_TIMEOUT + Duration::from_secs(1),
        "four calls took {:?}",
        started.elapsed()
    );

    proxy.restore().await;
    let deadline = Instant::now() + Duration::from_secs(20);
    while store.check_ready().await.is_err() {
        assert!(Instant::now() < deadline, "the store did not recover");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(store.get_rig("lab").await.expect("v1 kept").version, 1);
    let (rig, _) = store.put_version("lab", cameras(2.0)).await.expect("v2");
    assert_eq!(
        rig.version, 2,
        "the failed write during the outage wrote nothing"
    );
}

#[tokio::test]
async fn kept_versions_stop_at_the_limit() {
    let Some(admin) = admin_url() else { return };
    let database = TestDatabase::create(&admin).await;
    let store = postgres_store(&database.url).await;
    let writes = MAX_KEPT_VERSIONS + 3;
    for i in 1..=writes {
        store
            .put_version("lab", cameras(i as f64))
            .await
            .expect("write");
    }
    let oldest = writes - MAX_KEPT_VERSIONS;
    assert!(matches!(
        store.get_version("lab", oldest - 1).await,
        Err(RigError::NoVersion { .. })
    ));
    let kept = store.get_version("lab", oldest).await.expect("oldest kept");
    assert_eq!(kept.cameras[0].translation[0], oldest as f64);
}

#[tokio::test]
async fn replicas_starting_together_migrate_once_and_a_newer_schema_is_refused() {
    let Some(admin) = admin_url() else { return };
    let database = TestDatabase::create(&admin).await;
    let racing: Vec<_> = (0..4)
        .map(|_| {
            let store = PostgresRigStore::connect(&database.url).expect("store");
            tokio::spawn(async move { store.ensure_schema().await })
        })
        .collect();
    for task in racing {
        task.await
            .expect("task")
            .expect("every replica sees the schema current");
    }
    let (client, connection) = tokio_postgres::connect(&database.url, tokio_postgres::NoTls)
        .await
        .expect("connect");
    tokio::spawn(connection);
    let steps = client
        .query_one("SELECT count(*) FROM upose3d_schema", &[])
        .await
        .expect("schema rows");
    assert_eq!(steps.get::<_, i64>(0), 1, "migrated once");

    execute(
        &database.url,
        "INSERT INTO upose3d_schema (version) VALUES (999)",
    )
    .await;
    let late = PostgresRigStore::connect(&database.url).expect("store");
    let error = late.ensure_schema().await.unwrap_err();
    assert!(
        error.to_string().contains("newer than this server"),
        "{error}"
    );
    assert!(matches!(
        late.get_rig("lab").await,
        Err(RigError::Store { .. })
    ));
}

#[tokio::test]
async fn a_file_store_migrates_with_its_versions_and_a_differing_rig_is_a_conflict() {
    let Some(admin) = admin_url() else { return };
    let database = TestDatabase::create(&admin).await;
    let folder = tempfile::tempdir().expect("dir");
    let files = FileRigStore::open(folder.path()).expect("files");
    for x in [1.0, 2.0, 3.0] {
        files.put_version("lab", cameras(x)).expect("lab");
    }
    files.put_version("stage", cameras(7.0)).expect("stage");
    files.put_version("same", cameras(8.0)).expect("same");
    let target = postgres_store(&database.url).await;
    target
        .put_version("stage", cameras(70.0))
        .await
        .expect("differs");
    target
        .put_version("same", cameras(8.0))
        .await
        .expect("equal");

    let report = migrate_files_to(&files, &target, false)
        .await
        .expect("migrate");
    let outcome = |id: &str| report.iter().find(|(r, _)| r == id).map(|(_, o)| o.clone());
    assert_eq!(
        outcome("lab"),
        Some(MigrationOutcome::Copied {
            version: 3,
            kept: 2
        })
    );
    assert_eq!(
        outcome("same"),
        Some(MigrationOutcome::AlreadyThere { version: 1 })
    );
    assert_eq!(
        outcome("stage"),
        Some(MigrationOutcome::Conflict {
            from_version: 1,
            to_version: 1
        })
    );
    assert_eq!(
        target.get_version("lab", 2).await.expect("history").cameras[0].translation[0],
        2.0
    );
    assert_eq!(
        target.get_rig("stage").await.expect("kept").cameras[0].translation[0],
        70.0
    );

    let again = migrate_files_to(&files, &target, true)
        .await
        .expect("again");
    let outcome = |id: &str| again.iter().find(|(r, _)| r == id).map(|(_, o)| o.clone());
    assert_eq!(
        outcome("lab"),
        Some(MigrationOutcome::AlreadyThere { version: 3 })
    );
    assert_eq!(
        outcome("stage"),
        Some(MigrationOutcome::Overwritten { version: 2 })
    );
    assert_eq!(
        target.get_rig("stage").await.expect("new").cameras[0].translation[0],
        7.0
    );
    assert_eq!(
        files.get_rig("stage").expect("files untouched").cameras[0].translation[0],
        7.0
    );
}
