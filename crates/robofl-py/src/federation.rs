//! A federation from Python: its parts, the server strategy of each method, a client's
//! round, and `robofl server`'s whole round loop over an exchange function that another
//! engine supplies.
//!
//! The classes stay on the thread that made them (`unsendable`). Their Rust work —
//! opening a federation (which may pretrain a base), training a round, aggregating —
//! runs with the GIL released, so the host's Python threads (Flower's heartbeats among
//! them) keep running; `Federation.run` takes the GIL back only to call `exchange` and
//! `progress`.

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyString};
use robofl_federation::engine::{accept_uploads, Accepted, PeerFailure, RoundRecord, Transport};
use robofl_federation::messages::{Download, Upload};
use robofl_federation::method::Method;
use robofl_federation::strategy::NoArtifacts;
use robofl_net::client_store::ClientStore;
use robofl_net::wire::{blob_bytes, blob_of, decode_upload, encode_download};
use robofl_run::run_dir::{claim_run_dir, save_deployment};
use robofl_run::{run_federation, FederationParts, Progress, RunConfig};

use crate::robofl_error;

/// The federated methods by name (`robofl` is an alias of `mosaic-fard-pcea`).
#[pyfunction]
pub fn federated_methods() -> Vec<&'static str> {
    Method::federated().map(Method::name).collect()
}

fn federated_method(name: &str) -> PyResult<Method> {
    Method::federated_by_name(name).map_err(|e| robofl_error(format!("method: {e}")))
}

/// Everything a federation is built from, opened from a run config: the data, the task
/// silos of its manifest and the frozen base.
///
/// `Federation(run_dir)` opens it as the server does: the run directory is claimed for
/// the config (a directory started with another config is refused) and the base is
/// pretrained into `run_dir/base` unless it is there. `Federation(run_dir, base=DIR)` opens
/// it as a client does: the base must exist in `DIR` and nothing is written.
/// `min_participants` overrides the config's quorum (as `robofl server --min-participants`).
#[pyclass(unsendable, module = "robofl._core")]
pub struct Federation {
    parts: FederationParts,
    run_dir: PathBuf,
}

#[pymethods]
impl Federation {
    #[new]
    #[pyo3(signature = (run_dir, config = None, base = None, min_participants = None))]
    fn new(
        run_dir: PathBuf,
        config: Option<PathBuf>,
        base: Option<PathBuf>,
        min_participants: Option<usize>,
    ) -> PyResult<Self> {
        let mut run_config = RunConfig::load_or_default(config.as_ref()).map_err(robofl_error)?;
        let client_side = base.is_some();
        if let Some(base) = &base {
            run_config.base.checkpoint = base.display().to_string();
        }
        robofl_run::parts::check_config(&run_config).map_err(robofl_error)?;
        let claim = || if client_side { Ok(()) } else { claim_run_dir(&run_config, &run_dir) };
        let mut parts = Python::attach(|py| {
            py.detach(|| FederationParts::open(&run_config, &run_dir, claim, &mut |_| {}))
        })
        .map_err(robofl_error)?;
        if let Some(m) = min_participants {
            if m == 0 || m > parts.clients() {
                return Err(robofl_error(format!(
                    "min_participants: {m} is not between 1 and the {} clients of manifest '{}'",
                    parts.clients(),
                    run_config.manifest
                )));
            }
            parts.config.min_participants = m;
        }
        Ok(Federation { parts, run_dir })
    }

    /// Clients of the manifest (K): client k owns expert slot k.
    #[getter]
    fn clients(&self) -> usize {
        self.parts.clients()
    }

    /// The manifest's client names, by slot.
    #[getter]
    fn client_names(&self) -> Vec<String> {
        self.parts.silos.clients.iter().map(|(name, _)| name.clone()).collect()
    }

    #[getter]
    fn rounds(&self) -> usize {
        self.parts.config.rounds
    }

    /// Fewest uploads a round closes with (the config's, at most K).
    #[getter]
    fn min_participants(&self) -> usize {
        self.parts.engine(0).min_participants
    }

    #[getter]
    fn run_dir(&self) -> PathBuf {
        self.run_dir.clone()
    }

    /// The run config as JSON (what `config.json` of the run directory records).
    fn config_json(&self) -> String {
        serde_json::to_string(&self.parts.config).expect("run config serializes")
    }

    /// A digest (hex SHA-256) of everything a client's training depends on besides its
    /// download: the run config (paths, the method list and the quorum aside), the model
    /// config, the task silos, and the base checkpoint's bytes. A server and its clients
    /// must agree on it; the Flower app refuses a round whose digest differs.
    fn fingerprint(&self) -> PyResult<String> {
        use sha2::{Digest, Sha256};
        let p = &self.parts;
        let mut config = p.config.clone();
        config.origin.clear();
        config.methods.clear();
        config.model.clear();
        config.manifest.clear();
        config.base.checkpoint.clear();
        config.min_participants = 0;
        let mut h = Sha256::new();
        h.update(json_bytes(&config));
        h.update(json_bytes(&p.base.config));
        h.update(json_bytes(&(&p.silos.clients, &p.silos.server)));
        let base =
            robofl_run::base::base_dir(&p.config, &self.run_dir).join(robofl_model::checkpoint::BASE_FILE);
        h.update(std::fs::read(&base).map_err(|e| robofl_error(format!("{}: {e}", base.display())))?);
        Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
    }

    /// The paper's accounting per client and round (Table 3) of `method` in this
    /// federation, as `robofl simulate` reports it (see `robofl.resources`).
    fn resources<'py>(&self, py: Python<'py>, method: &str) -> PyResult<Bound<'py, PyAny>> {
        let m = federated_method(method)?;
        let p = &self.parts;
        let r = robofl_federation::comm::resources(
            &p.base.config,
            m,
            &p.config.lora,
            p.experts,
            p.client_experts,
        );
        crate::artifacts::to_python(py, &r)
    }

    /// The server strategy of `method`, fresh (round 0).
    fn strategy(&self, method: &str) -> PyResult<Strategy> {
        let method = federated_method(method)?;
        let inner = self.parts.strategy(method).map_err(robofl_error)?;
        let (clients, model) = (self.parts.clients(), self.parts.base.config.clone());
        Ok(Strategy { inner, clients, model, sent: None })
    }

    /// Client `client` of `method`: its silo's data and seeds, as `robofl simulate` builds it.
    fn client(&self, method: &str, client: usize) -> PyResult<Client> {
        let m = federated_method(method)?;
        let inner = self.parts.client(m, client).map_err(robofl_error)?;
        Ok(Client { inner, method: m.name().to_string() })
    }

    /// Run `method`'s rounds as `robofl server` does, under `run_dir/<method>/` (each round
    /// committed to disk; a run directory that holds finished rounds resumes after the
    /// last), carrying each round through `exchange`: it gets `{client: download bytes}`
    /// and returns, for each client that answered, its upload bytes, or a string saying why
    /// it did not. Uploads are validated, a round with fewer than `min_participants`
    /// accepted uploads ends the run with an error, and the deployment is written to
    /// `run_dir/<method>/deployment/`, whose path is returned. `progress`, if given, gets
    /// one line per stage and round.
    #[pyo3(signature = (method, exchange, progress = None))]
    fn run(
        &self,
        py: Python<'_>,
        method: &str,
        exchange: Py<PyAny>,
        progress: Option<Py<PyAny>>,
    ) -> PyResult<PathBuf> {
        let method = federated_method(method)?;
        let method_dir = self.run_dir.join(method.name());
        let mut transport = ExchangeTransport { exchange, raised: None };
        let say = |line: String| {
            if let Some(p) = &progress {
                // A failing progress callback must not stop the federation.
                let _ = Python::attach(|py| p.call1(py, (line,)).map(drop));
            }
        };
        let mut on_progress = |p: Progress| match p {
            Progress::Stage(s) => say(s),
            Progress::Resumed { method, round } => say(format!("{method}: resuming after round {round}")),
            Progress::Round { method, record } => say(round_line(method, record)),
        };
        let parts = &self.parts;
        let outcome = py.detach(|| {
            run_federation(parts, method, &mut transport, &method_dir, &mut on_progress, |_, _| Ok(()))
        });
        if let Some(raised) = transport.raised.take() {
            return Err(raised);
        }
        outcome.map_err(robofl_error)?;
        Ok(method_dir.join("deployment"))
    }
}

fn json_bytes(value: &impl serde::Serialize) -> Vec<u8> {
    serde_json::to_vec(value).expect("configs serialize")
}

fn round_line(method: Method, r: &RoundRecord) -> String {
    let mut line = format!(
        "{method}: round {} with clients {:?} ({:.1} s, server loss {:.4})",
        r.round, r.participants, r.seconds, r.server_mean_loss
    );
    for f in r.failures.iter().chain(&r.rejected) {
        line.push_str(&format!("; client {}: {}", f.client, f.reason));
    }
    line
}

/// The round engine's transport over a Python function (see [`Federation::run`]).
struct ExchangeTransport {
    exchange: Py<PyAny>,
    /// The exception the function raised: the run stops and Python sees it.
    raised: Option<PyErr>,
}

impl Transport for ExchangeTransport {
    fn exchange(&mut self, downloads: &[Download]) -> Vec<Result<Upload, PeerFailure>> {
        let fail_all = |reason: &str| {
            downloads
                .iter()
                .map(|d| Err(PeerFailure { client: d.client, reason: reason.to_string() }))
                .collect()
        };
        if self.raised.is_some() {
            return fail_all("the exchange function failed in an earlier round");
        }
        match Python::attach(|py| self.call(py, downloads)) {
            Ok(results) => results,
            Err(e) => {
                self.raised = Some(e);
                fail_all("the exchange function raised an exception")
            }
        }
    }
}

impl ExchangeTransport {
    fn call(&self, py: Python<'_>, downloads: &[Download]) -> PyResult<Vec<Result<Upload, PeerFailure>>> {
        let sent = PyDict::new(py);
        for d in downloads {
            sent.set_item(d.client, PyBytes::new(py, &encode_download(d)))?;
        }
        let replies = self.exchange.bind(py).call1((sent,))?;
        let replies = replies.cast::<PyDict>().map_err(|_| {
            robofl_error("the exchange function must return a dict of client -> upload bytes or reason")
        })?;
        let mut results = Vec::new();
        for d in downloads {
            let failure = |reason: String| Err(PeerFailure { client: d.client, reason });
            let result = match replies.get_item(d.client)? {
                None => failure("no reply".into()),
                Some(reply) => {
                    if let Ok(bytes) = reply.cast::<PyBytes>() {
                        decode_upload(bytes.as_bytes(), &format!("client {} upload", d.client))
                            .map_err(|e| PeerFailure { client: d.client, reason: e.to_string() })
                    } else if let Ok(reason) = reply.cast::<PyString>() {
                        failure(reason.to_str()?.to_string())
                    } else {
                        failure("the reply is neither upload bytes nor a reason".into())
                    }
                }
            };
            results.push(result);
        }
        Ok(results)
    }
}

/// A method's server strategy, step by step: open a round (its downloads), aggregate the
/// uploads that came back, save and restore its state, write what it deploys.
#[pyclass(unsendable, module = "robofl._core")]
pub struct Strategy {
    inner: Box<dyn robofl_federation::strategy::Strategy>,
    /// K, and the model the deployment is written for.
    clients: usize,
    model: robofl_model::ModelConfig,
    /// The downloads of the round opened last, to check uploads against.
    sent: Option<Vec<Download>>,
}

#[pymethods]
impl Strategy {
    #[getter]
    fn name(&self) -> String {
        self.inner.name().to_string()
    }

    /// Open `round` (1-based) for `clients`: `{client: download bytes}`.
    fn configure_round<'py>(
        &mut self,
        py: Python<'py>,
        round: usize,
        clients: Vec<usize>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let k = self.clients;
        if round == 0 {
            return Err(robofl_error("round: rounds are numbered from 1"));
        }
        if let Some(bad) = clients.iter().find(|&&c| c >= k) {
            return Err(robofl_error(format!("clients: there is no client {bad} (the manifest has {k})")));
        }
        let inner = &mut self.inner;
        let downloads = py.detach(|| inner.configure_round(round, &clients)).map_err(robofl_error)?;
        let out = PyDict::new(py);
        for d in &downloads {
            out.set_item(d.client, PyBytes::new(py, &encode_download(d)))?;
        }
        self.sent = Some(downloads);
        Ok(out)
    }

    /// Aggregate the uploads of the open round, each checked against what was sent (round,
    /// slot, tensor names, shapes, finiteness; one per client). Returns a report:
    /// `accepted` client ids, `rejected` `(client, reason)` pairs, `server_steps`,
    /// `server_mean_loss` and the strategy's `notes`. With no acceptable upload nothing is
    /// aggregated and `RoboflError` says why.
    fn aggregate<'py>(
        &mut self,
        py: Python<'py>,
        round: usize,
        uploads: Vec<Vec<u8>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let Some(sent) = self.sent.as_ref().filter(|s| s.first().is_some_and(|d| d.round == round)) else {
            return Err(robofl_error(format!("round {round} is not open (call configure_round first)")));
        };
        let mut results = Vec::new();
        for (i, bytes) in uploads.iter().enumerate() {
            results.push(Ok(decode_upload(bytes, &format!("upload {i}")).map_err(robofl_error)?));
        }
        let Accepted { uploads, rejected, .. } = accept_uploads(round, sent, results);
        if uploads.is_empty() {
            let why: Vec<String> =
                rejected.iter().map(|f| format!("client {}: {}", f.client, f.reason)).collect();
            return Err(robofl_error(format!("round {round}: no upload was accepted ({})", why.join("; "))));
        }
        let inner = &mut self.inner;
        let report =
            py.detach(|| inner.aggregate(round, &uploads, &mut NoArtifacts)).map_err(robofl_error)?;
        self.sent = None;
        let out = PyDict::new(py);
        out.set_item("accepted", uploads.iter().map(|u| u.client).collect::<Vec<_>>())?;
        out.set_item("rejected", rejected.iter().map(|f| (f.client, f.reason.clone())).collect::<Vec<_>>())?;
        out.set_item("server_steps", report.server_logs.len())?;
        let n = report.server_logs.len().max(1) as f64;
        out.set_item("server_mean_loss", report.server_logs.iter().map(|l| l.loss).sum::<f64>() / n)?;
        let notes = PyDict::new(py);
        for (k, v) in &report.notes {
            notes.set_item(k, v)?;
        }
        out.set_item("notes", notes)?;
        Ok(out)
    }

    /// Everything the strategy carries to the next round, as one safetensors object.
    fn save_state<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &blob_bytes(&self.inner.save_state()))
    }

    /// Continue from `save_state()`'s bytes of the same method and config.
    fn restore_state(&mut self, state: &[u8]) -> PyResult<()> {
        let blob = blob_of(state, "strategy state").map_err(robofl_error)?;
        self.inner.restore_state(&blob).map_err(robofl_error)?;
        self.sent = None;
        Ok(())
    }

    /// Write what each task owner deploys to `dir` (`server.safetensors`,
    /// `client_K.safetensors`, the adapter-checkpoint layout `robofl eval --adapter` reads);
    /// returns the files written.
    fn save_deployment(&self, dir: PathBuf) -> PyResult<Vec<PathBuf>> {
        let deployment = self.inner.deployment();
        save_deployment(&dir, &deployment, &self.model).map_err(robofl_error)?;
        let mut files = vec![dir.join("server.safetensors")];
        files.extend((0..deployment.clients.len()).map(|k| dir.join(format!("client_{k}.safetensors"))));
        Ok(files)
    }
}

/// One task-silo client: its learner (adapter, head, optimizer, loader position) and seeds.
#[pyclass(unsendable, module = "robofl._core")]
pub struct Client {
    inner: robofl_federation::client::Client,
    method: String,
}

#[pymethods]
impl Client {
    #[getter]
    fn id(&self) -> usize {
        self.inner.id
    }

    #[getter]
    fn name(&self) -> String {
        self.inner.name.clone()
    }

    /// Training frames of the client's silo.
    #[getter]
    fn frames(&self) -> usize {
        self.inner.frames()
    }

    /// Train one round: a download object in, the upload object out.
    fn run_round<'py>(&mut self, py: Python<'py>, download: &[u8]) -> PyResult<Bound<'py, PyBytes>> {
        let d = robofl_net::wire::decode_download(download, "download").map_err(robofl_error)?;
        let inner = &mut self.inner;
        let upload = py.detach(|| inner.run_round(&d)).map_err(robofl_error)?;
        Ok(PyBytes::new(py, &robofl_net::wire::encode_upload(&upload)))
    }

    /// Answer a download for a transport that starts a fresh process per message (a
    /// Flower SuperNode): restore the learner from `state_dir`, train the round once and
    /// commit learner and upload there before returning it; the same round asked again
    /// gets the same upload, never a second training.
    fn answer<'py>(
        &mut self,
        py: Python<'py>,
        download: &[u8],
        state_dir: PathBuf,
    ) -> PyResult<Bound<'py, PyBytes>> {
        let object = ClientStore::new(state_dir)
            .answer(&mut self.inner, &self.method, download)
            .map_err(robofl_error)?;
        Ok(PyBytes::new(py, &object))
    }

    /// The learner's state as one safetensors object.
    fn save_state<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &blob_bytes(&self.inner.save_state()))
    }

    fn restore_state(&mut self, state: &[u8]) -> PyResult<()> {
        let blob = blob_of(state, "client state").map_err(robofl_error)?;
        self.inner.restore_state(&blob).map_err(robofl_error)
    }
}
