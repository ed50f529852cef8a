use super::*;

/// A program with the kinds of flags the binaries have.
#[derive(Debug, clap::Parser)]
#[command(name = "infer-api")]
struct Cli {
    #[command(flatten)]
    file: ConfigFile,
    /// A number with a default.
    #[arg(long, env = "SQUEEZEPOSE_CONFIG_TEST_WORKERS", default_value_t = 1)]
    infer_workers: usize,
    /// A string with a default.
    #[arg(long, default_value = "tract")]
    engine: String,
    /// A switch.
    #[arg(long)]
    migrate: bool,
    /// A repeated value.
    #[arg(long)]
    tag: Vec<String>,
}

/// The same with a subcommand, as `squeezepose serve`.
#[derive(Debug, clap::Parser)]
#[command(name = "squeezepose")]
struct Root {
    #[command(subcommand)]
    command: Sub,
}

#[derive(Debug, clap::Subcommand)]
enum Sub {
    Serve(Cli),
    Other {
        #[arg(long, default_value_t = 0)]
        n: u32,
    },
}

fn file(text: &str) -> tempfile_lite::File {
    tempfile_lite::File::new(text)
}

/// A file in the temporary folder, removed on drop (the crate takes no dev-dependencies).
mod tempfile_lite {
    use std::path::PathBuf;
    use std::sync::atomic::{AtomicU32, Ordering};

    pub(super) struct File(pub(super) PathBuf);

    impl File {
        pub(super) fn new(text: &str) -> Self {
            static N: AtomicU32 = AtomicU32::new(0);
            let path = std::env::temp_dir().join(format!(
                "squeezepose-config-test-{}-{}.toml",
                std::process::id(),
                N.fetch_add(1, Ordering::Relaxed)
            ));
            std::fs::write(&path, text).unwrap();
            Self(path)
        }
        pub(super) fn arg(&self) -> String {
            self.0.display().to_string()
        }
    }

    impl Drop for File {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

fn parse_with(text: &str, extra: &[&str]) -> Result<Cli, clap::Error> {
    let f = file(text);
    let mut args = vec!["infer-api".to_owned(), "--config".into(), f.arg()];
    args.extend(extra.iter().map(|s| s.to_string()));
    try_parse_from::<Cli, _, _>("infer-api", args)
}

#[test]
fn the_file_sets_what_flags_leave_at_their_default() {
    let cli = parse_with("infer_workers = 3\nengine = \"ort\"\nmigrate = true\n", &[]).unwrap();
    assert_eq!(cli.infer_workers, 3);
    assert_eq!(cli.engine, "ort");
    assert!(cli.migrate);
}

#[test]
fn a_flag_wins_over_the_file() {
    let cli = parse_with(
        "infer_workers = 3\nengine = \"ort\"\n",
        &["--infer-workers", "7"],
    )
    .unwrap();
    assert_eq!(cli.infer_workers, 7);
    assert_eq!(cli.engine, "ort");
}

#[test]
fn the_programs_table_wins_over_the_top_level_and_other_tables_are_ignored() {
    let text = "infer_workers = 2\nengine = \"ort\"\n\
                [infer-api]\ninfer_workers = 5\n\
                [render-worker]\nwhatever = 1\n";
    let cli = parse_with(text, &[]).unwrap();
    assert_eq!(cli.infer_workers, 5);
    assert_eq!(cli.engine, "ort");
}

#[test]
fn an_unknown_key_is_an_error_that_names_it_and_the_known_keys() {
    let e = parse_with("infer_wrokers = 3\n", &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown key `infer_wrokers`"), "{e}");
    assert!(e.contains("infer_workers, engine, migrate, tag"), "{e}");
}

#[test]
fn an_unknown_table_is_an_error() {
    let e = parse_with("[infer_api]\ninfer_workers = 3\n", &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown table [infer_api]"), "{e}");
}

#[test]
fn a_switch_takes_a_boolean_and_false_leaves_it_off() {
    assert!(!parse_with("migrate = false\n", &[]).unwrap().migrate);
    let e = parse_with("migrate = \"yes\"\n", &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("`migrate` is a switch"), "{e}");
}

#[test]
fn an_array_gives_a_repeated_flag() {
    let cli = parse_with("tag = [\"a\", \"b\"]\n", &[]).unwrap();
    assert_eq!(cli.tag, ["a", "b"]);
    let e = parse_with("tag = [[1]]\n", &[]).unwrap_err().to_string();
    assert!(e.contains("must be a string, number or boolean"), "{e}");
}

#[test]
fn a_value_the_flag_refuses_is_refused_as_from_the_command_line() {
    let e = parse_with("infer_workers = \"many\"\n", &[]).unwrap_err();
    assert_eq!(e.kind(), clap::error::ErrorKind::ValueValidation);
}

#[test]
fn bad_toml_a_missing_file_and_an_oversized_file_are_errors_naming_the_file() {
    let e = parse_with("infer_workers = \n", &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("is not valid TOML"), "{e}");
    let missing = std::env::temp_dir().join("squeezepose-config-test-missing.toml");
    let e = try_parse_from::<Cli, _, _>(
        "infer-api",
        ["infer-api", "--config", missing.to_str().unwrap()],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("squeezepose-config-test-missing.toml"), "{e}");
    let big = format!("# {}\n", "x".repeat(MAX_FILE_BYTES as usize));
    let e = parse_with(&big, &[]).unwrap_err().to_string();
    assert!(e.contains("more than the 1048576"), "{e}");
}

#[test]
fn a_subcommand_reads_its_own_table() {
    let f = file("engine = \"top\"\n[serve]\nengine = \"ort\"\ninfer_workers = 4\n");
    let root = try_parse_from::<Root, _, _>(
        "serve",
        ["squeezepose", "serve", "--config", &f.arg(), "--migrate"],
    )
    .unwrap();
    let Sub::Serve(cli) = root.command else {
        panic!("not serve")
    };
    assert_eq!(
        (cli.engine.as_str(), cli.infer_workers, cli.migrate),
        ("ort", 4, true)
    );
    // A subcommand without --config parses as usual.
    let root = try_parse_from::<Root, _, _>("serve", ["squeezepose", "other", "--n", "2"]).unwrap();
    assert!(matches!(root.command, Sub::Other { n: 2 }));
}

#[test]
fn keys_list_the_long_flags_but_config() {
    use clap::CommandFactory;
    assert_eq!(
        keys(&Cli::command()),
        ["infer_workers", "engine", "migrate", "tag"]
    );
}

/// The environment sits between the file and the flags. Setting a variable needs `unsafe` in
/// this edition, so the test runs itself again as a child with the variable set.
#[test]
fn the_environment_wins_over_the_file() {
    const CHILD: &str = "SQUEEZEPOSE_CONFIG_TEST_CHILD";
    if std::env::var_os(CHILD).is_some() {
        let cli = parse_with("infer_workers = 3\nengine = \"ort\"\n", &[]).unwrap();
        assert_eq!(cli.infer_workers, 9, "the environment's value");
        assert_eq!(cli.engine, "ort", "the file's value");
        return;
    }
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["tests::the_environment_wins_over_the_file", "--exact"])
        .env(CHILD, "1")
        .env("SQUEEZEPOSE_CONFIG_TEST_WORKERS", "9")
        .env_remove(CONFIG_ENV)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("1 passed"),
        "the child's assertions failed or did not run: {}\n{stdout}{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}
