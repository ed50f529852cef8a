//! `squeezepose-config`: the configuration file of the squeezepose binaries, layered under their
//! environment variables and flags (as zero2prod's configuration does): a value given as a flag
//! wins over its `SQUEEZEPOSE_*` environment twin, which wins over the file, which wins over the
//! built-in default.
//!
//! The file is TOML. Its keys are the program's long flag names with `-` written `_`
//! (`--infer-workers 4` is `infer_workers = 4`), so `--help` documents every key. Keys at the top
//! apply to the program that reads the file; a table named after a program (`[infer-api]`,
//! `[render-worker]`, `[trainer-worker]`, `[serve]`) applies to that program only and wins over the
//! top-level keys, so one file can configure every process of a deployment:
//!
//! ```toml
//! database_url = "postgres://squeezepose@db/squeezepose"
//! storage = "s3://fleet-models?region=eu-central-1"
//!
//! [infer-api]
//! infer_workers = 4
//! engine = "auto"
//! ```
//!
//! A key the program does not know, or a table that names no program, is an error that names
//! it: a typo never passes silently. The file is named by `--config FILE` or `SQUEEZEPOSE_CONFIG`.
//! Only what is a flag can be set in the file; the sandbox limits
//! (`SQUEEZEPOSE_*_MEMORY_MB` and the like) are environment variables only.
//!
//! Binaries call [`parse`] instead of `clap::Parser::parse`; their argument struct flattens a
//! [`ConfigFile`].

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use clap::parser::ValueSource;
use clap::{ArgAction, ArgMatches, Command};

/// The environment twin of `--config`.
pub const CONFIG_ENV: &str = "SQUEEZEPOSE_CONFIG";

/// The tables a file may hold, one per program that reads it.
pub const SECTIONS: &[&str] = &["infer-api", "render-worker", "trainer-worker", "serve"];

/// Largest configuration file read, bytes.
pub const MAX_FILE_BYTES: u64 = 1024 * 1024;

/// The `--config` flag, flattened into a program's (or a subcommand's) arguments.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigFile {
    /// Configuration file (TOML): keys are the long flag names with `_` for `-`; flags and
    /// SQUEEZEPOSE_* variables win over it. See deploy/config/ for examples.
    #[arg(long = "config", env = CONFIG_ENV, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// Parses the process's arguments into `C` with the configuration file layered under the
/// environment and the flags, or prints the error (or the help) and exits, as clap does.
/// `program` names the file's table that applies (one of [`SECTIONS`]).
pub fn parse<C: clap::Parser>(program: &str) -> C {
    match try_parse_from::<C, _, _>(program, std::env::args_os()) {
        Ok(c) => c,
        Err(e) => e.exit(),
    }
}

/// [`parse`] over given arguments (the first is the program's name), returning the error.
pub fn try_parse_from<C, I, T>(program: &str, args: I) -> Result<C, clap::Error>
where
    C: clap::Parser,
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let mut args: Vec<OsString> = args.into_iter().map(Into::into).collect();
    let mut command = C::command();
    let matches = command.try_get_matches_from_mut(args.clone())?;
    let extra = {
        let (leaf, leaf_matches) = leaf(&command, &matches);
        match leaf_matches.try_get_one::<PathBuf>("config") {
            Ok(Some(path)) => {
                read(path, program).and_then(|layer| flags_from(&layer, leaf, leaf_matches, path))
            }
            // No file given, or a subcommand that takes none.
            _ => return C::from_arg_matches(&matches).map_err(|e| e.format(&mut command)),
        }
    };
    let extra = extra.map_err(|m| invalid(&mut command, m))?;
    // Flags go after the leaf subcommand's name (the end), before a `--` if there is one.
    let at = args.iter().position(|a| a == "--").unwrap_or(args.len());
    args.splice(at..at, extra);
    let matches = command.try_get_matches_from_mut(args)?;
    C::from_arg_matches(&matches).map_err(|e| e.format(&mut command))
}

fn invalid(command: &mut Command, message: String) -> clap::Error {
    clap::Error::raw(clap::error::ErrorKind::InvalidValue, format!("{message}\n")).format(command)
}

/// The innermost subcommand given and its matches.
fn leaf<'a>(command: &'a Command, matches: &'a ArgMatches) -> (&'a Command, &'a ArgMatches) {
    let (mut command, mut matches) = (command, matches);
    while let Some((name, sub)) = matches.subcommand() {
        match command.find_subcommand(name) {
            Some(c) => (command, matches) = (c, sub),
            None => break,
        }
    }
    (command, matches)
}

/// The keys of `file` that apply to `program`: the top level's, then its table's over them.
fn read(file: &Path, program: &str) -> Result<Vec<(String, toml::Value)>, String> {
    let shown = file.display();
    let meta = std::fs::metadata(file).map_err(|e| format!("config file {shown}: {e}"))?;
    if meta.len() > MAX_FILE_BYTES {
        return Err(format!(
            "config file {shown} is {} bytes, more than the {MAX_FILE_BYTES} a config file may have",
            meta.len()
        ));
    }
    let text = std::fs::read_to_string(file).map_err(|e| format!("config file {shown}: {e}"))?;
    let table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| format!("config file {shown} is not valid TOML: {e}"))?;
    let mut top = Vec::new();
    let mut own = Vec::new();
    for (key, value) in table {
        match value {
            toml::Value::Table(section) => {
                if !SECTIONS.contains(&key.as_str()) {
                    return Err(format!(
                        "config file {shown}: unknown table [{key}] (tables name a program: {})",
                        SECTIONS.join(", ")
                    ));
                }
                if key == program {
                    own.extend(section);
                }
            }
            value => top.push((key, value)),
        }
    }
    // The program's own table wins: its keys replace the top level's.
    top.retain(|(k, _)| !own.iter().any(|(o, _)| o == k));
    top.extend(own);
    Ok(top)
}

/// The flags that set the file's values the command line and environment left unset.
fn flags_from(
    layer: &[(String, toml::Value)],
    command: &Command,
    matches: &ArgMatches,
    file: &Path,
) -> Result<Vec<OsString>, String> {
    let shown = file.display();
    let mut flags = Vec::new();
    for (key, value) in layer {
        let long = key.replace('_', "-");
        let arg = command
            .get_arguments()
            .find(|a| a.get_long() == Some(long.as_str()) && long != "config")
            .ok_or_else(|| {
                format!(
                    "config file {shown}: unknown key `{key}` for {} (keys: {})",
                    command.get_name(),
                    keys(command).join(", ")
                )
            })?;
        let id = arg.get_id().as_str();
        if matches!(
            matches.value_source(id),
            Some(ValueSource::CommandLine | ValueSource::EnvVariable)
        ) {
            continue; // a higher layer set it
        }
        let flag = OsString::from(format!("--{long}"));
        match (arg.get_action(), value) {
            (ArgAction::SetTrue, toml::Value::Boolean(b)) => {
                if *b {
                    flags.push(flag);
                }
            }
            (ArgAction::SetTrue | ArgAction::SetFalse, _) => {
                return Err(format!(
                    "config file {shown}: `{key}` is a switch: write true or false"
                ));
            }
            (_, toml::Value::Array(items)) => {
                for item in items {
                    flags.push(flag.clone());
                    flags.push(scalar(key, item, file)?.into());
                }
            }
            (_, v) => {
                flags.push(flag);
                flags.push(scalar(key, v, file)?.into());
            }
        }
    }
    Ok(flags)
}

fn scalar(key: &str, value: &toml::Value, file: &Path) -> Result<String, String> {
    match value {
        toml::Value::String(s) => Ok(s.clone()),
        toml::Value::Integer(i) => Ok(i.to_string()),
        toml::Value::Float(f) => Ok(f.to_string()),
        toml::Value::Boolean(b) => Ok(b.to_string()),
        other => Err(format!(
            "config file {}: `{key}` must be a string, number or boolean, not {}",
            file.display(),
            other.type_str()
        )),
    }
}

/// Every key a program's file may set: its long flags (but `--config`), written with `_`.
pub fn keys(command: &Command) -> Vec<String> {
    command
        .get_arguments()
        .filter_map(|a| a.get_long())
        .filter(|l| !matches!(*l, "config" | "help" | "version"))
        .map(|l| l.replace('-', "_"))
        .collect()
}

#[cfg(test)]
mod tests;
