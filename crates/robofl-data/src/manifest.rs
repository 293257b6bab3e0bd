//! Task-silo manifests (paper, "Evaluation Protocol" and appendix manifests): which tasks
//! each client owns and which form the server's residual group.
//!
//! A manifest is a TOML file:
//!
//! ```toml
//! name = "builtin"
//! benchmark = "robofl built-in suite"
//! task_count = 16          # every task of the benchmark, assigned exactly once
//!
//! [[clients]]              # client k is the k-th entry; it owns expert slot k
//! name = "reach"           # optional
//! tasks = ["reach_red", "reach_green", "reach_blue"]
//!
//! [server]
//! tasks = ["reach_yellow", "press_yellow", "push_blue_right", "place_blue_right"]
//! ```
//!
//! Validation on load: at least two clients (MoSAIC needs E = K > 1), no empty client, no
//! task assigned twice (the error names the task and both owners), and exactly
//! `task_count` distinct tasks; [`Manifest::check_against`] also names every task of a
//! known task list that is missing or unknown.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClientSilo {
    #[serde(default)]
    pub name: Option<String>,
    pub tasks: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerGroup {
    pub tasks: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub name: String,
    #[serde(default)]
    pub benchmark: String,
    pub task_count: usize,
    pub clients: Vec<ClientSilo>,
    pub server: ServerGroup,
    /// Where the manifest was read from (a file, or `NAME (embedded)`), for errors.
    #[serde(skip)]
    pub source: String,
}

/// Who owns a task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Owner {
    Client(usize),
    Server,
}

impl std::fmt::Display for Owner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Owner::Client(k) => write!(f, "client {k}"),
            Owner::Server => write!(f, "the server"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("manifest {file}: {source}")]
    Io { file: String, source: std::io::Error },
    #[error("manifest {file}: {message}")]
    Parse { file: String, message: String },
    #[error("manifest {file}: task '{task}' is assigned to {first} and {second}")]
    Duplicate { file: String, task: String, first: Owner, second: Owner },
    #[error("manifest {file}: client {client} has no tasks")]
    EmptyClient { file: String, client: usize },
    #[error("manifest {file}: needs at least 2 clients (E = K > 1), found {found}")]
    TooFewClients { file: String, found: usize },
    #[error("manifest {file}: assigns {found} distinct tasks, task_count says {expected}")]
    Count { file: String, found: usize, expected: usize },
    #[error("manifest {file}: task '{task}' of the benchmark is assigned to nobody")]
    Missing { file: String, task: String },
    #[error("manifest {file}: task '{task}' ({owner}) is not a task of this benchmark")]
    Unknown { file: String, task: String, owner: Owner },
}

const EMBEDDED: [(&str, &str); 5] = [
    ("builtin", include_str!("../../../configs/manifests/builtin.toml")),
    ("robotwin2", include_str!("../../../configs/manifests/robotwin2.toml")),
    ("rlbench", include_str!("../../../configs/manifests/rlbench.toml")),
    ("franka", include_str!("../../../configs/manifests/franka.toml")),
    ("metaworld-mt50", include_str!("../../../configs/manifests/metaworld-mt50.toml")),
];

impl Manifest {
    /// An embedded manifest by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self, ManifestError> {
        if let Some((_, text)) = EMBEDDED.iter().find(|(n, _)| *n == name_or_path) {
            return Self::parse(text, &format!("{name_or_path} (embedded)"));
        }
        let text = std::fs::read_to_string(Path::new(name_or_path))
            .map_err(|source| ManifestError::Io { file: name_or_path.to_string(), source })?;
        Self::parse(&text, name_or_path)
    }

    pub fn parse(text: &str, file: &str) -> Result<Self, ManifestError> {
        let mut m: Manifest = crate::toml_file::from_str(text)
            .map_err(|message| ManifestError::Parse { file: file.to_string(), message })?;
        m.validate(file)?;
        m.source = file.to_string();
        Ok(m)
    }

    fn validate(&self, file: &str) -> Result<(), ManifestError> {
        let file = file.to_string();
        if self.clients.len() < 2 {
            return Err(ManifestError::TooFewClients { file, found: self.clients.len() });
        }
        if let Some(k) = self.clients.iter().position(|c| c.tasks.is_empty()) {
            return Err(ManifestError::EmptyClient { file, client: k });
        }
        let owners = self.owners_checked(&file)?;
        if owners.len() != self.task_count {
            return Err(ManifestError::Count { file, found: owners.len(), expected: self.task_count });
        }
        Ok(())
    }

    fn owners_checked(&self, file: &str) -> Result<BTreeMap<String, Owner>, ManifestError> {
        let mut owners: BTreeMap<String, Owner> = BTreeMap::new();
        let assignments = self
            .clients
            .iter()
            .enumerate()
            .flat_map(|(k, c)| c.tasks.iter().map(move |t| (t, Owner::Client(k))))
            .chain(self.server.tasks.iter().map(|t| (t, Owner::Server)));
        for (task, owner) in assignments {
            if let Some(first) = owners.insert(task.clone(), owner) {
                return Err(ManifestError::Duplicate {
                    file: file.to_string(),
                    task: task.clone(),
                    first,
                    second: owner,
                });
            }
        }
        Ok(owners)
    }

    /// Task → owner.
    pub fn owners(&self) -> BTreeMap<String, Owner> {
        self.owners_checked(&self.name).expect("validated on load")
    }

    pub fn num_clients(&self) -> usize {
        self.clients.len()
    }

    /// Check the manifest against the benchmark's full task list: every listed task is
    /// assigned, and nothing else is.
    pub fn check_against<'a>(&self, tasks: impl IntoIterator<Item = &'a str>) -> Result<(), ManifestError> {
        let owners = self.owners();
        let known: Vec<&str> = tasks.into_iter().collect();
        // A misspelt task is named as such before the task it stands for goes missing.
        for (t, owner) in &owners {
            if !known.contains(&t.as_str()) {
                return Err(ManifestError::Unknown {
                    file: self.source.clone(),
                    task: t.clone(),
                    owner: *owner,
                });
            }
        }
        for t in &known {
            if !owners.contains_key(*t) {
                return Err(ManifestError::Missing { file: self.source.clone(), task: t.to_string() });
            }
        }
        Ok(())
    }

    /// Display name of client `k`.
    pub fn client_name(&self, k: usize) -> String {
        match &self.clients[k].name {
            Some(n) => format!("client {k} ({n})"),
            None => format!("client {k}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TaskSuite;

    #[test]
    fn embedded_manifests_load_with_the_papers_counts() {
        let counts = [
            ("builtin", 4, 16, 4),
            ("robotwin2", 8, 50, 7),
            ("rlbench", 4, 8, 2),
            ("franka", 4, 6, 2),
            ("metaworld-mt50", 8, 50, 7),
        ];
        for (name, clients, tasks, server) in counts {
            let m = Manifest::load(name).unwrap();
            assert_eq!(
                (m.num_clients(), m.owners().len(), m.server.tasks.len()),
                (clients, tasks, server),
                "{name}"
            );
        }
        let rt = Manifest::load("robotwin2").unwrap();
        let sizes: Vec<usize> = rt.clients.iter().map(|c| c.tasks.len()).collect();
        assert_eq!(sizes, vec![5, 7, 8, 6, 5, 3, 6, 3], "paper's per-client counts");
        assert_eq!(rt.owners()["hanging_mug"], Owner::Server);
    }

    #[test]
    fn builtin_manifest_covers_the_suite() {
        let suite = TaskSuite::builtin();
        Manifest::load("builtin")
            .unwrap()
            .check_against(suite.tasks.iter().map(|t| t.name.as_str()))
            .unwrap();
    }

    #[test]
    fn duplicate_task_names_both_owners() {
        let text = r#"
name = "x"
task_count = 3
[[clients]]
tasks = ["a", "b"]
[[clients]]
tasks = ["c"]
[server]
tasks = ["b"]
"#;
        let err = Manifest::parse(text, "x.toml").unwrap_err().to_string();
        assert_eq!(err, "manifest x.toml: task 'b' is assigned to client 0 and the server");
    }

    #[test]
    fn empty_client_missing_and_unknown_tasks_are_named() {
        let empty = "name = \"x\"\ntask_count = 1\n[[clients]]\ntasks = [\"a\"]\n[[clients]]\ntasks = []\n[server]\ntasks = []\n";
        assert_eq!(
            Manifest::parse(empty, "e.toml").unwrap_err().to_string(),
            "manifest e.toml: client 1 has no tasks"
        );
        let m = Manifest::load("builtin").unwrap();
        let mut tasks: Vec<String> = TaskSuite::builtin().tasks.iter().map(|t| t.name.clone()).collect();
        tasks.push("reach_purple".into());
        let err = m.check_against(tasks.iter().map(String::as_str)).unwrap_err().to_string();
        assert!(err.contains("'reach_purple'") && err.contains("assigned to nobody"), "{err}");
        let err = m.check_against(tasks[1..16].iter().map(String::as_str)).unwrap_err().to_string();
        assert!(err.contains("'reach_red'") && err.contains("client 0"), "{err}");
        let count = "name = \"x\"\ntask_count = 4\n[[clients]]\ntasks = [\"a\"]\n[[clients]]\ntasks = [\"b\"]\n[server]\ntasks = [\"c\"]\n";
        assert!(Manifest::parse(count, "c.toml")
            .unwrap_err()
            .to_string()
            .contains("3 distinct tasks, task_count says 4"));
    }
}
