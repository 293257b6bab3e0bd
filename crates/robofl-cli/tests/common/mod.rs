//! What the command-line tests share: the binary, a smoke-scale federation config, and a
//! guard that kills a spawned process when a test ends.

#![allow(dead_code)]

use std::process::{Child, Command};

pub fn robofl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_robofl"))
}

/// A federation on the built-in suite small enough for a test: tiny model, 1 episode per
/// task, 2 local and 2 server steps per round, batch 4, 1 evaluation episode.
pub fn tiny_federation(seed: u64, methods: &[&str], rounds: usize, base_checkpoint: &str) -> String {
    let methods: Vec<String> = methods.iter().map(|m| format!("\"{m}\"")).collect();
    format!(
        r#"
model = "tiny"
manifest = "builtin"
seed = {seed}
methods = [{methods}]
rounds = {rounds}
local_steps = 2
server_steps = 2
client_batch_size = 4
server_batch_size = 4
lr = 1e-3
final_lr = 1e-4
warmup_fraction = 0.0
episodes_per_task = 1
min_participants = 4
eval_episodes = 1
eval_execute = 4

[base]
checkpoint = "{base_checkpoint}"
pretrain_steps = 2
pretrain_batch_size = 4
pretrain_lr = 1e-3
pretrain_noise = 0.6
pretrain_episodes = 1

[lora]
rank = 4
alpha = 8.0
dropout = 0.05

[routing]
top_k = 2

[fedmoe]
experts = 0
client_experts = 0
"#,
        methods = methods.join(", ")
    )
}

/// Kills (and reaps) the process when dropped, so a failing test leaves nothing running.
pub struct Killed(pub Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A spawned process whose stderr lines are collected as they come, so a test can wait
/// for an event in its log.
pub struct Watched {
    pub child: Killed,
    lines: std::sync::mpsc::Receiver<String>,
    pub seen: Vec<String>,
}

impl Watched {
    pub fn spawn(mut command: Command) -> Watched {
        use std::io::BufRead;
        let mut child = command
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("spawning robofl");
        let stderr = child.stderr.take().expect("piped stderr");
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Watched { child: Killed(child), lines, seen: Vec::new() }
    }

    /// Wait (at most `limit`) for a log line containing every one of `parts`.
    pub fn wait_for(&mut self, parts: &[&str], limit: std::time::Duration) -> String {
        let until = std::time::Instant::now() + limit;
        if let Some(l) = self.seen.iter().find(|l| parts.iter().all(|p| l.contains(p))) {
            return l.clone();
        }
        loop {
            let left = until.saturating_duration_since(std::time::Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if parts.iter().all(|p| line.contains(p)) {
                        return line;
                    }
                }
                Err(_) => {
                    panic!("no log line with {parts:?} within {limit:?}; seen:\n{}", self.seen.join("\n"))
                }
            }
        }
    }

    /// Wait (at most `limit`) for the process to end; its exit code, and the rest of its log.
    pub fn finish(&mut self, limit: std::time::Duration) -> Option<i32> {
        let until = std::time::Instant::now() + limit;
        loop {
            if let Some(status) = self.child.0.try_wait().unwrap() {
                while let Ok(line) = self.lines.recv_timeout(std::time::Duration::from_millis(200)) {
                    self.seen.push(line);
                }
                return status.code();
            }
            if std::time::Instant::now() > until {
                panic!("still running after {limit:?}; seen:\n{}", self.seen.join("\n"));
            }
            while let Ok(line) = self.lines.try_recv() {
                self.seen.push(line);
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }

    pub fn log(&self) -> String {
        self.seen.join("\n")
    }
}

/// A free port on 127.0.0.1.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Pretrain a smoke-scale base (2 steps) into `base`.
pub fn pretrain_tiny_base(base: &std::path::Path) {
    let o = robofl()
        .args(["pretrain", "--steps", "2", "--batch-size", "4", "--episodes", "1", "--warmup", "1", "--out"])
        .arg(base)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Pretrain a smoke-scale base into `dir/base` and write a `rounds`-round config for
/// `method` beside it; returns (config file, base dir).
pub fn tiny_setup(
    dir: &std::path::Path,
    method: &str,
    rounds: usize,
) -> (std::path::PathBuf, std::path::PathBuf) {
    let base = dir.join("base");
    pretrain_tiny_base(&base);
    let cfg = dir.join("federation.toml");
    std::fs::write(&cfg, tiny_federation(5, &[method], rounds, &base.display().to_string())).unwrap();
    (cfg, base)
}

/// `robofl client` for slot `id` of `method` at `url`, committing to `state_dir`; the
/// caller adds `--certs DIR` or `--insecure`.
pub fn federation_client(
    method: &str,
    url: &str,
    id: usize,
    cfg: &std::path::Path,
    base: &std::path::Path,
    state_dir: &std::path::Path,
) -> Command {
    let mut c = robofl();
    c.args(["client", "--method", method, "--server", url, "--id", &id.to_string()])
        .arg("--config")
        .arg(cfg)
        .arg("--base")
        .arg(base)
        .arg("--state-dir")
        .arg(state_dir);
    c
}

/// `GET /metrics` of a server's metrics endpoint on 127.0.0.1:`port`.
pub fn metrics(port: u16) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(10))).unwrap();
    write!(s, "GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    text
}
