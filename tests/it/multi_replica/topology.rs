//! The workloads of `deploy/k8s/base` run as local processes, for the multi-replica test: what
//! the kubelet would do with a pod spec, on one machine.
//!
//! [`Manifests::load`] reads the kustomization without kustomize: its `resources` (files, and
//! folders with their own kustomization) and the ConfigMaps its `configMapGenerator` makes from
//! files. [`Cluster::launch`] starts a pod's first container as a process:
//! - the command is the manifest's `command` + `args`, its program taken from the folder of the
//!   built binaries (the image's `/usr/local/bin`);
//! - the environment is the manifest's, and nothing else (`env_clear`): plain values as written,
//!   `secretKeyRef` and `configMapKeyRef` from the test's Secret and the manifests' ConfigMaps
//!   (with the test's overrides: the storage URL of the local S3), plus what the image sets
//!   (`TMPDIR`, `ORT_DYLIB_PATH`);
//! - each `containerPort` gets a free loopback port, and an environment value that listens on it
//!   (`0.0.0.0:8080`) is rewritten to that port;
//! - ConfigMap volumes are written out under the replica's own folder at their `mountPath`, an
//!   `emptyDir` is a folder there, and environment values under a mount path point into it;
//! - probes are URLs on the mapped ports.

use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

/// The objects of a kustomize base and the files of its generated ConfigMaps.
pub(crate) struct Manifests {
    pub(crate) objects: Vec<Value>,
    /// Generated ConfigMap name → key → content.
    pub(crate) generated: HashMap<String, BTreeMap<String, String>>,
}

fn yaml_documents(path: &Path) -> Vec<Value> {
    use serde::Deserialize;
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_norway::Deserializer::from_str(&text)
        .map(|doc| Value::deserialize(doc).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
        .filter(|v| !v.is_null())
        .collect()
}

impl Manifests {
    /// Reads the kustomization in `dir`.
    pub(crate) fn load(dir: &Path) -> Manifests {
        let mut m = Manifests {
            objects: Vec::new(),
            generated: HashMap::new(),
        };
        m.read(dir);
        m
    }

    fn read(&mut self, dir: &Path) {
        let kustomization = yaml_documents(&dir.join("kustomization.yaml"))
            .pop()
            .unwrap_or_else(|| panic!("{}: empty kustomization", dir.display()));
        for r in kustomization["resources"].as_array().into_iter().flatten() {
            let path = dir.join(r.as_str().expect("a resource is a path"));
            if path.is_dir() {
                self.read(&path);
            } else {
                self.objects.extend(yaml_documents(&path));
            }
        }
        for g in kustomization["configMapGenerator"]
            .as_array()
            .into_iter()
            .flatten()
        {
            let name = g["name"]
                .as_str()
                .expect("a generator has a name")
                .to_owned();
            let files = self.generated.entry(name).or_default();
            for f in g["files"].as_array().into_iter().flatten() {
                let f = f.as_str().unwrap();
                // `key=path` or `path` (the key is the file name).
                let (key, path) = match f.split_once('=') {
                    Some((k, p)) => (k.to_owned(), p),
                    None => (
                        Path::new(f)
                            .file_name()
                            .unwrap()
                            .to_str()
                            .unwrap()
                            .to_owned(),
                        f,
                    ),
                };
                let content = std::fs::read_to_string(dir.join(path))
                    .unwrap_or_else(|e| panic!("{}: {e}", dir.join(path).display()));
                files.insert(key, content);
            }
        }
    }

    /// The object of `kind` named `name`.
    pub(crate) fn get(&self, kind: &str, name: &str) -> &Value {
        self.objects
            .iter()
            .find(|o| o["kind"] == kind && o["metadata"]["name"] == name)
            .unwrap_or_else(|| panic!("no {kind} {name} in the manifests"))
    }

    /// The pod spec of a Deployment or Job.
    pub(crate) fn pod(&self, kind: &str, name: &str) -> &Value {
        &self.get(kind, name)["spec"]["template"]["spec"]
    }

    /// `data[key]` of the ConfigMap `name`: a manifest's or a generated one.
    fn config_map(&self, name: &str, key: &str) -> Option<String> {
        if let Some(files) = self.generated.get(name) {
            return files.get(key).cloned();
        }
        self.objects
            .iter()
            .find(|o| o["kind"] == "ConfigMap" && o["metadata"]["name"] == name)
            .and_then(|o| o["data"][key].as_str().map(str::to_owned))
    }
}

/// Where the replicas run and what the manifests leave to the cluster.
pub(crate) struct Cluster {
    pub(crate) manifests: Manifests,
    /// Folder of the built binaries.
    pub(crate) bin_dir: PathBuf,
    /// Each replica's files go in a folder of its name here.
    pub(crate) root: PathBuf,
    /// `(secret, key)` → value.
    pub(crate) secrets: HashMap<(String, String), String>,
    /// `(config map, key)` → value, over the manifests' own.
    pub(crate) config_overrides: HashMap<(String, String), String>,
    /// Environment the image sets (its `ENV` lines).
    pub(crate) image_env: Vec<(String, String)>,
}

/// A running replica: its process, its output lines, its ports.
pub(crate) struct Replica {
    pub(crate) name: String,
    pub(crate) child: Child,
    lines: Arc<Mutex<Vec<String>>>,
    /// Container port name → loopback port.
    pub(crate) ports: HashMap<String, u16>,
    /// The readiness and liveness probes' URLs.
    pub(crate) readiness: Option<String>,
    pub(crate) liveness: Option<String>,
    pub(crate) termination_grace: Duration,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The line without terminal colour codes.
fn plain(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            // CSI: ESC [ … final byte in @..~
            for c in chars.by_ref() {
                if ('@'..='~').contains(&c) && c != '[' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

impl Cluster {
    /// Starts the first container of the pod spec of `kind`/`name` as the replica `replica`.
    pub(crate) fn launch(&self, kind: &str, name: &str, replica: &str) -> Replica {
        let pod = self.manifests.pod(kind, name);
        let container = &pod["containers"][0];
        let home = self.root.join(replica);
        std::fs::create_dir_all(&home).unwrap();

        let mut env = BTreeMap::new();
        for (k, v) in &self.image_env {
            env.insert(k.clone(), v.clone());
        }
        for e in container["env"].as_array().into_iter().flatten() {
            let key = e["name"].as_str().unwrap().to_owned();
            let value = if let Some(v) = e["value"].as_str() {
                Some(v.to_owned())
            } else if let Some(r) = e["valueFrom"].get("secretKeyRef") {
                let id = (
                    r["name"].as_str().unwrap().to_owned(),
                    r["key"].as_str().unwrap().to_owned(),
                );
                let v = self.secrets.get(&id).cloned();
                assert!(
                    v.is_some() || r["optional"] == true,
                    "{name}: {key} needs the secret {id:?}"
                );
                v
            } else if let Some(r) = e["valueFrom"].get("configMapKeyRef") {
                let (cm, k) = (r["name"].as_str().unwrap(), r["key"].as_str().unwrap());
                let v = self
                    .config_overrides
                    .get(&(cm.to_owned(), k.to_owned()))
                    .cloned()
                    .or_else(|| self.manifests.config_map(cm, k));
                assert!(
                    v.is_some() || r["optional"] == true,
                    "{name}: {key} needs {cm}/{k}"
                );
                v
            } else {
                panic!("{name}: env {key} has neither a value nor a known valueFrom: {e}")
            };
            if let Some(v) = value {
                env.insert(key, v);
            }
        }

        // Ports: each container port on a free loopback port, and the addresses that listen on it.
        let mut ports = HashMap::new();
        for p in container["ports"].as_array().into_iter().flatten() {
            let port = p["containerPort"].as_u64().unwrap();
            let host = free_port();
            ports.insert(p["name"].as_str().unwrap_or_default().to_owned(), host);
            ports.insert(port.to_string(), host);
            for v in env.values_mut() {
                if v.ends_with(&format!(":{port}")) && v.parse::<std::net::SocketAddr>().is_ok() {
                    *v = format!("127.0.0.1:{host}");
                }
            }
        }

        // Volumes at their mount paths, under the replica's folder.
        let mut mounts = Vec::new();
        for m in container["volumeMounts"].as_array().into_iter().flatten() {
            let mount = m["mountPath"].as_str().unwrap();
            let at = home.join(mount.trim_start_matches('/'));
            std::fs::create_dir_all(&at).unwrap();
            let volume = pod["volumes"]
                .as_array()
                .into_iter()
                .flatten()
                .find(|v| v["name"] == m["name"])
                .unwrap_or_else(|| panic!("{name}: no volume {}", m["name"]));
            if let Some(cm) = volume.get("configMap") {
                let cm_name = cm["name"].as_str().unwrap();
                let items: Vec<(String, String)> = match cm["items"].as_array() {
                    Some(items) => items
                        .iter()
                        .map(|i| {
                            (
                                i["key"].as_str().unwrap().to_owned(),
                                i["path"].as_str().unwrap().to_owned(),
                            )
                        })
                        .collect(),
                    None => self
                        .manifests
                        .generated
                        .get(cm_name)
                        .into_iter()
                        .flat_map(|f| f.keys())
                        .map(|k| (k.clone(), k.clone()))
                        .collect(),
                };
                let sub_path = m["subPath"].as_str();
                for (key, path) in items {
                    let content = self
                        .manifests
                        .config_map(cm_name, &key)
                        .unwrap_or_else(|| panic!("{name}: no {cm_name}/{key}"));
                    match sub_path {
                        Some(sp) if sp == path => std::fs::write(&at, content).unwrap(),
                        Some(_) => {}
                        None => std::fs::write(at.join(&path), content).unwrap(),
                    }
                }
            } else if volume.get("emptyDir").is_none() {
                panic!(
                    "{name}: volume {} is neither a ConfigMap nor an emptyDir",
                    m["name"]
                );
            }
            mounts.push((mount.to_owned(), at.display().to_string()));
        }
        // Values under a mount path point into the replica's copy of it (the longest one).
        for v in env.values_mut() {
            let under = |m: &str| v == m || v.starts_with(&format!("{}/", m.trim_end_matches('/')));
            if let Some((mount, at)) = mounts
                .iter()
                .filter(|(m, _)| under(m))
                .max_by_key(|(m, _)| m.len())
            {
                *v = format!("{at}{}", &v[mount.len()..]);
            }
        }

        let command: Vec<String> = container["command"]
            .as_array()
            .unwrap_or_else(|| panic!("{name}: the container names its command"))
            .iter()
            .chain(container["args"].as_array().into_iter().flatten())
            .map(|c| c.as_str().unwrap().to_owned())
            .collect();
        let program = self.bin_dir.join(&command[0]);
        assert!(
            program.is_file(),
            "{} is not built: `cargo build --workspace --bins` (cargo test --workspace builds it)",
            program.display()
        );
        let mut child = Command::new(&program)
            .args(&command[1..])
            .env_clear()
            .envs(&env)
            .current_dir(&home)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("{}: {e}", program.display()));
        let lines = Arc::new(Mutex::new(Vec::new()));
        let stdout = child.stdout.take().unwrap();
        let stderr = child.stderr.take().unwrap();
        collect(
            stdout,
            lines.clone(),
            replica,
            self.root.join(format!("{replica}.log")),
        );
        collect(
            stderr,
            lines.clone(),
            replica,
            self.root.join(format!("{replica}.err.log")),
        );

        let probe = |p: &Value| -> Option<String> {
            let get = p.get("httpGet")?;
            let port = match &get["port"] {
                Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            let host = ports
                .get(&port)
                .unwrap_or_else(|| panic!("{name}: probe port {port} is not a container port"));
            Some(format!("http://127.0.0.1:{host}{}", get["path"].as_str()?))
        };
        Replica {
            name: replica.to_owned(),
            readiness: probe(&container["readinessProbe"]),
            liveness: probe(&container["livenessProbe"]),
            termination_grace: Duration::from_secs(
                pod["terminationGracePeriodSeconds"].as_u64().unwrap_or(30),
            ),
            child,
            lines,
            ports,
        }
    }
}

/// Reads `stream` line by line into `lines` and a log file, on a thread.
fn collect(
    stream: impl Read + Send + 'static,
    lines: Arc<Mutex<Vec<String>>>,
    replica: &str,
    file: PathBuf,
) {
    let replica = replica.to_owned();
    std::thread::spawn(move || {
        use std::io::Write;
        let mut log = std::fs::File::create(file).ok();
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            let line = plain(&line);
            if let Some(f) = log.as_mut() {
                let _ = writeln!(f, "{line}");
            }
            if std::env::var_os("SQUEEZEPOSE_TEST_SHOW_LOGS").is_some() {
                eprintln!("[{replica}] {line}");
            }
            lines.lock().unwrap().push(line);
        }
    });
}

impl Replica {
    /// Its output so far.
    pub(crate) fn lines(&self) -> Vec<String> {
        self.lines.lock().unwrap().clone()
    }

    /// Whether a line of its output contains `needle`.
    pub(crate) fn logged(&self, needle: &str) -> bool {
        self.lines
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains(needle))
    }

    /// The ids of the jobs it claimed (its `job claimed` log lines), in order.
    pub(crate) fn claimed_jobs(&self) -> Vec<i64> {
        self.lines()
            .iter()
            .filter(|l| l.contains("job claimed"))
            .filter_map(|l| {
                let rest = &l[l.find("job_id=")? + 7..];
                let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
                digits.parse().ok()
            })
            .collect()
    }

    /// Sends `signal` (`TERM`, `KILL`).
    pub(crate) fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .args([format!("-{signal}"), self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success(), "kill -{signal} {}", self.name);
    }

    /// Waits up to `limit` for the process to exit; its status.
    pub(crate) fn wait_exit(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return Some(status);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The last lines of its output, for failure messages.
    pub(crate) fn tail(&self, n: usize) -> String {
        let lines = self.lines();
        let from = lines.len().saturating_sub(n);
        format!("--- {} ---\n{}", self.name, lines[from..].join("\n"))
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
