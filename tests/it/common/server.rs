//! `squeezepose serve` as a child process, for the end-to-end tests of the service.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// `squeezepose serve` in a child process; stopped with SIGTERM on drop.
pub(crate) struct Server {
    pub(crate) child: Child,
    pub(crate) http: String,
    pub(crate) grpc: String,
    pub(crate) admin_key: String,
}

impl Server {
    pub(crate) fn start(database_url: &str, storage: &str) -> Server {
        Self::start_with_env(database_url, storage, &[])
    }

    /// The server with extra environment variables.
    pub(crate) fn start_with_env(
        database_url: &str,
        storage: &str,
        vars: &[(&str, &str)],
    ) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_squeezepose"))
            .envs(vars.iter().copied())
            .args([
                "serve",
                "--listen",
                "127.0.0.1:0",
                "--grpc-listen",
                "127.0.0.1:0",
                "--database-url",
                database_url,
                "--storage",
                storage,
                "--model-poll-ms",
                "200",
                "--infer-workers",
                "2",
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let (mut http, mut grpc, mut admin_key) = (None, None, None);
        let deadline = Instant::now() + Duration::from_secs(60);
        while http.is_none() || grpc.is_none() || admin_key.is_none() {
            let line = rx
                .recv_timeout(deadline.saturating_duration_since(Instant::now()))
                .expect("serve printed its addresses and admin key");
            if let Some(v) = line.strip_prefix("http: ") {
                http = Some(v.to_owned());
            } else if let Some(v) = line.strip_prefix("grpc: ") {
                grpc = Some(v.to_owned());
            } else if let Some(v) = line.strip_prefix("admin key: ") {
                admin_key = Some(v.to_owned());
            }
        }
        Server {
            child,
            http: http.unwrap(),
            grpc: grpc.unwrap(),
            admin_key: admin_key.unwrap(),
        }
    }

    /// SIGTERM, then waits for a clean exit.
    pub(crate) fn stop(mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(status.success(), "serve exited with {status}");
                return;
            }
            assert!(Instant::now() < deadline, "serve did not stop on SIGTERM");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The status and body of a plain `GET` on `base` (`http://HOST:PORT`) + `path`, over a raw
/// HTTP/1.0 connection.
pub(crate) fn http_get_status(base: &str, path: &str) -> (u16, String) {
    use std::io::{Read, Write};
    let host = base.trim_start_matches("http://");
    let mut stream = std::net::TcpStream::connect(host).unwrap();
    write!(stream, "GET {path} HTTP/1.0\r\nHost: {host}\r\n\r\n").unwrap();
    let mut answer = String::new();
    stream.read_to_string(&mut answer).unwrap();
    let (head, body) = answer.split_once("\r\n\r\n").unwrap();
    let status = head
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("not HTTP: {head}"));
    (status, body.to_owned())
}

/// The body of a plain `GET` that must answer 200.
pub(crate) fn http_get(base: &str, path: &str) -> String {
    let (status, body) = http_get_status(base, path);
    assert_eq!(status, 200, "GET {path}: {body}");
    body
}
