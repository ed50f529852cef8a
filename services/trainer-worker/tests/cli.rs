//! The `squeezepose-trainer-worker` binary's command line: its flags and their environment
//! twins, and the configuration file layered under them (a file the program refuses stops it
//! before it connects to anything).

use std::process::Command;

fn worker() -> Command {
    Command::new(env!("CARGO_BIN_EXE_squeezepose-trainer-worker"))
}

#[test]
fn help_lists_every_flag_with_its_environment_twin() {
    let out = worker().arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    for (flag, env) in [
        ("--database-url", "SQUEEZEPOSE_DATABASE_URL"),
        ("--storage", "SQUEEZEPOSE_STORAGE"),
        ("--migrate", "SQUEEZEPOSE_MIGRATE"),
        ("--gpu", "SQUEEZEPOSE_TRAIN_GPU"),
        ("--config", "SQUEEZEPOSE_CONFIG"),
    ] {
        assert!(
            help.contains(flag) && help.contains(env),
            "{flag} / {env} in\n{help}"
        );
    }
}

#[test]
fn a_bad_config_file_stops_the_worker_with_the_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("trainer.toml");
    for (text, reason) in [
        (
            "[trainer-worker]\ngpu = \"first\"\n",
            "invalid value 'first'",
        ),
        ("[trainers]\ngpu = 0\n", "unknown table [trainers]"),
        (
            "gpu = 0\ninfer_workers = 2\n",
            "unknown key `infer_workers`",
        ),
    ] {
        std::fs::write(&file, text).unwrap();
        let out = worker().arg("--config").arg(&file).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{text}: {stderr}");
        assert!(stderr.contains(reason), "{text}: {stderr}");
    }
}
