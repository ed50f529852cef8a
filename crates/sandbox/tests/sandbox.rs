//! The sandbox against real child processes: this test binary is its own child (`harness =
//! false`: `main` dispatches the tasks below, then runs the cases, each starting children of
//! this executable under limits).

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use squeezepose_sandbox::{
    Failure, Isolation, Limits, Reporter, Sandbox, Task, TaskError, dispatch, read_json, write_json,
};

/// Doubles the number in `in.json` into `out.json`, reporting progress twice.
fn double(dir: &Path, r: &Reporter) -> Result<(), TaskError> {
    let n: u64 = read_json(dir, "in.json")?;
    r.progress(0.5, "halfway");
    write_json(dir, "out.json", &(2 * n))?;
    r.progress(1.0, "done");
    Ok(())
}

/// Allocates (and touches) the number of MiB in `in.json`.
fn allocate(dir: &Path, _: &Reporter) -> Result<(), TaskError> {
    let mib: usize = read_json(dir, "in.json")?;
    let mut v: Vec<u8> = Vec::with_capacity(mib << 20);
    v.resize(mib << 20, 1);
    write_json(
        dir,
        "out.json",
        &v.iter().map(|&b| u64::from(b)).sum::<u64>(),
    )
}

/// Spins the CPU until cancelled (never, in a child).
fn spin(_: &Path, r: &Reporter) -> Result<(), TaskError> {
    let mut x = 0u64;
    while !r.is_cancelled() {
        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
    }
    Err(TaskError::retryable("cancelled"))
}

fn refuse(_: &Path, _: &Reporter) -> Result<(), TaskError> {
    Err(TaskError::permanent("the input is bad: line 3"))
}

fn panics(_: &Path, _: &Reporter) -> Result<(), TaskError> {
    panic!("a bug in a decoder")
}

const DOUBLE: Task = Task {
    name: "double",
    run: double,
};
const ALLOCATE: Task = Task {
    name: "allocate",
    run: allocate,
};
const SPIN: Task = Task {
    name: "spin",
    run: spin,
};
const REFUSE: Task = Task {
    name: "refuse",
    run: refuse,
};
const PANICS: Task = Task {
    name: "panics",
    run: panics,
};

fn child(limits: Limits) -> Sandbox {
    Sandbox {
        isolation: Isolation::Program(std::env::current_exe().expect("current exe")),
        limits,
    }
}

fn folder_with<T: serde::Serialize>(input: &T) -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    write_json(dir.path(), "in.json", input).expect("request");
    dir
}

async fn a_child_does_the_work_and_reports_progress() {
    let dir = folder_with(&21u64);
    let seen = Arc::new(Mutex::new(Vec::new()));
    let s = seen.clone();
    let sandbox = child(Limits {
        memory_bytes: Some(256 << 20),
        cpu_seconds: Some(30),
        wall: Some(Duration::from_secs(60)),
    });
    assert!(sandbox.isolates(&DOUBLE));
    sandbox
        .run(&DOUBLE, dir.path(), move |p, m| {
            s.lock().unwrap().push((p, m.to_owned()))
        })
        .await
        .expect("the child succeeds");
    let out: u64 = read_json(dir.path(), "out.json").unwrap();
    assert_eq!(out, 42);
    assert_eq!(
        *seen.lock().unwrap(),
        vec![(0.5, "halfway".to_owned()), (1.0, "done".to_owned())]
    );
}

async fn the_same_task_in_process_gives_the_same_result() {
    let dir = folder_with(&5u64);
    let sandbox = Sandbox {
        isolation: Isolation::InProcess,
        limits: Limits::default(),
    };
    assert!(!sandbox.isolates(&DOUBLE));
    sandbox.run(&DOUBLE, dir.path(), |_, _| {}).await.unwrap();
    assert_eq!(read_json::<u64>(dir.path(), "out.json").unwrap(), 10);
}

async fn an_allocation_beyond_the_memory_limit_kills_the_child_not_us() {
    let limits = Limits {
        memory_bytes: Some(128 << 20),
        ..Default::default()
    };
    // Within the limit it works…
    let dir = folder_with(&16usize);
    child(limits)
        .run(&ALLOCATE, dir.path(), |_, _| {})
        .await
        .expect("16 MiB fit in 128");
    assert_eq!(read_json::<u64>(dir.path(), "out.json").unwrap(), 16 << 20);
    // …beyond it the child aborts, and the failure says how.
    let dir = folder_with(&1024usize);
    let e = child(limits)
        .run(&ALLOCATE, dir.path(), |_, _| {})
        .await
        .unwrap_err();
    let Failure::Died(message) = e else {
        panic!("expected a death, got {e:?}")
    };
    assert!(
        message.starts_with("the allocate process was aborted (SIGABRT)"),
        "{message}"
    );
    assert!(message.contains("memory allocation of"), "{message}");
    assert!(
        message.ends_with("(limits: 128 MiB of memory)"),
        "{message}"
    );
    assert!(!dir.path().join("out.json").exists());
}

async fn the_cpu_limit_stops_an_endless_loop() {
    let dir = folder_with(&0u64);
    let started = Instant::now();
    let e = child(Limits {
        cpu_seconds: Some(1),
        wall: Some(Duration::from_secs(120)),
        ..Default::default()
    })
    .run(&SPIN, dir.path(), |_, _| {})
    .await
    .unwrap_err();
    assert!(
        matches!(&e, Failure::Died(m) if m.contains("ran out of its CPU time (SIGXCPU)")),
        "{e:?}"
    );
    assert!(started.elapsed() < Duration::from_secs(100));
}

async fn the_wall_clock_limit_stops_a_child_that_would_run_forever() {
    let dir = folder_with(&0u64);
    let e = child(Limits {
        wall: Some(Duration::from_millis(500)),
        ..Default::default()
    })
    .run(&SPIN, dir.path(), |_, _| {})
    .await
    .unwrap_err();
    assert!(
        matches!(&e, Failure::Died(m) if m.contains("ran past its time limit")),
        "{e:?}"
    );
}

async fn dropping_the_run_kills_the_child() {
    let dir = folder_with(&0u64);
    let sandbox = child(Limits::default());
    let run = sandbox.run(&SPIN, dir.path(), |_, _| {});
    // The future is dropped after 300 ms (a cancelled job); the child must go with it.
    assert!(
        tokio::time::timeout(Duration::from_millis(300), run)
            .await
            .is_err()
    );
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let children = children_running();
        if children == 0 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "{children} spin children still running"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Processes whose parent is this one (Linux /proc).
fn children_running() -> usize {
    let me = std::process::id().to_string();
    std::fs::read_dir("/proc")
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| {
            std::fs::read_to_string(e.path().join("stat")).is_ok_and(|s| {
                // pid (comm) state ppid …; comm may hold spaces, so split after the last ')'.
                let state_ppid: Vec<&str> = s
                    .rsplit_once(')')
                    .map(|(_, r)| r.split_whitespace().take(2).collect())
                    .unwrap_or_default();
                state_ppid.len() == 2 && state_ppid[1] == me && state_ppid[0] != "Z"
            })
        })
        .count()
}

async fn a_task_error_and_a_panic_are_told_apart() {
    let dir = folder_with(&0u64);
    let e = child(Limits::default())
        .run(&REFUSE, dir.path(), |_, _| {})
        .await
        .unwrap_err();
    assert_eq!(
        e,
        Failure::Task(TaskError::permanent("the input is bad: line 3"))
    );
    let e = child(Limits::default())
        .run(&PANICS, dir.path(), |_, _| {})
        .await
        .unwrap_err();
    assert!(
        matches!(&e, Failure::Died(m) if m.starts_with("the panics process panicked") && m.contains("a bug in a decoder")),
        "{e:?}"
    );
}

async fn a_program_without_the_task_is_a_clear_failure() {
    let dir = folder_with(&0u64);
    let unknown = Task {
        name: "not-a-task",
        run: refuse,
    };
    let e = child(Limits::default())
        .run(&unknown, dir.path(), |_, _| {})
        .await
        .unwrap_err();
    assert!(
        matches!(&e, Failure::Died(m) if m.contains("could not set itself up") && m.contains("no task \"not-a-task\"")),
        "{e:?}"
    );
}

/// One test case: its future.
type Case = std::pin::Pin<Box<dyn std::future::Future<Output = ()>>>;

fn main() {
    dispatch(&[DOUBLE, ALLOCATE, SPIN, REFUSE, PANICS]);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let cases: Vec<(&str, Case)> = vec![
        (
            "a_child_does_the_work_and_reports_progress",
            Box::pin(a_child_does_the_work_and_reports_progress()),
        ),
        (
            "the_same_task_in_process_gives_the_same_result",
            Box::pin(the_same_task_in_process_gives_the_same_result()),
        ),
        (
            "an_allocation_beyond_the_memory_limit_kills_the_child_not_us",
            Box::pin(an_allocation_beyond_the_memory_limit_kills_the_child_not_us()),
        ),
        (
            "the_cpu_limit_stops_an_endless_loop",
            Box::pin(the_cpu_limit_stops_an_endless_loop()),
        ),
        (
            "the_wall_clock_limit_stops_a_child_that_would_run_forever",
            Box::pin(the_wall_clock_limit_stops_a_child_that_would_run_forever()),
        ),
        (
            "dropping_the_run_kills_the_child",
            Box::pin(dropping_the_run_kills_the_child()),
        ),
        (
            "a_task_error_and_a_panic_are_told_apart",
            Box::pin(a_task_error_and_a_panic_are_told_apart()),
        ),
        (
            "a_program_without_the_task_is_a_clear_failure",
            Box::pin(a_program_without_the_task_is_a_clear_failure()),
        ),
    ];
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let mut ran = 0;
    for (name, case) in cases {
        if !filter.is_empty() && !filter.iter().any(|f| name.contains(f.as_str())) {
            continue;
        }
        println!("test {name} ...");
        rt.block_on(case);
        println!("test {name} ... ok");
        ran += 1;
    }
    println!("\ntest result: ok. {ran} passed");
}
