//! Concurrent requests answered together. A few inference threads (one per core for the
//! stand-in; one for InternVLA-A1, whose weights fill memory once) each own a copy of the
//! policy and take turns at one queue; connections hand over their read requests and wait
//! for their answers. A thread that takes a request also takes every request already
//! waiting and, while it holds fewer than its share of the open sessions (open sessions
//! over threads, rounded up), waits up to a short gathering window for more; then one
//! forward answers the batch. A lone client never waits; clients that ask at about the
//! same time share forwards and both cores.
//!
//! Each request keeps its own noise generator, and the stand-in's batch rows do not mix,
//! so a request's actions are those it would get alone.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use rand_chacha::ChaCha8Rng;

use crate::policy::{ActionChunk, ServedPolicy};
use crate::request::{ParsedRequest, RequestError};

/// How requests are gathered and answered.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchConfig {
    /// Inference threads, each with its own copy of the policy (at least 1; an
    /// InternVLA-A1 policy always gets one).
    pub workers: usize,
    /// Requests answered by one forward at most (1: one at a time).
    pub max_batch: usize,
    /// How long the first request of a batch may wait for the other open sessions'
    /// requests (zero: take only those already waiting).
    pub window: Duration,
}

impl Default for BatchConfig {
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        BatchConfig { workers: cores, max_batch: 16, window: Duration::from_millis(2) }
    }
}

/// A request's answer and what it cost.
pub struct Answer {
    pub result: Result<ActionChunk, RequestError>,
    /// The request's noise generator, advanced past the noise it used.
    pub rng: ChaCha8Rng,
    /// From hand-over to the start of its batch's forward.
    pub queue_ms: f64,
    /// The batch's forward.
    pub infer_ms: f64,
    /// Requests answered by that forward.
    pub batch_size: usize,
}

struct Job {
    request: ParsedRequest,
    rng: ChaCha8Rng,
    handed_over: Instant,
    reply: mpsc::Sender<Answer>,
}

/// The inference threads' door; cloned into every connection.
#[derive(Clone)]
pub struct InferenceQueue {
    jobs: mpsc::Sender<Job>,
}

impl InferenceQueue {
    /// Start the inference threads. `open_sessions` counts the sessions that may send a
    /// request (the gathering never waits for more requests than that).
    pub fn start(policy: ServedPolicy, config: BatchConfig, open_sessions: Arc<AtomicUsize>) -> Self {
        let (jobs, waiting) = mpsc::channel::<Job>();
        let waiting = Arc::new(Mutex::new(waiting));
        let capacity = config.max_batch.clamp(1, policy.batch_capacity());
        let mut policies = vec![policy];
        while policies.len() < config.workers {
            match policies[0].replica() {
                Some(copy) => policies.push(copy),
                None => break,
            }
        }
        let workers = policies.len();
        for policy in policies {
            let (waiting, open_sessions, window) = (waiting.clone(), open_sessions.clone(), config.window);
            std::thread::spawn(move || loop {
                // One thread gathers at a time; the others compute meanwhile.
                let batch = {
                    let queue = waiting.lock().unwrap_or_else(|e| e.into_inner());
                    // Counted once a request is in hand: the sessions open now.
                    let share = || open_sessions.load(Ordering::SeqCst).div_ceil(workers);
                    gather(&queue, capacity, window, share)
                };
                match batch {
                    Some(batch) => answer(&policy, batch),
                    None => return,
                }
            });
        }
        InferenceQueue { jobs }
    }

    /// Hand `request` over and wait for its answer.
    pub fn infer(&self, request: ParsedRequest, rng: ChaCha8Rng) -> Result<Answer, RequestError> {
        let (reply, answer) = mpsc::channel();
        let gone = || RequestError("the inference thread has stopped".into());
        self.jobs.send(Job { request, rng, handed_over: Instant::now(), reply }).map_err(|_| gone())?;
        answer.recv().map_err(|_| gone())
    }
}

/// The next batch: one request (waited for), then those already waiting and, within
/// `window`, those still to come, until `share()` (at most `capacity`) are in hand: the
/// rest are left to the next thread. `None` once every connection is gone.
fn gather(
    waiting: &mpsc::Receiver<Job>,
    capacity: usize,
    window: Duration,
    share: impl Fn() -> usize,
) -> Option<Vec<Job>> {
    let mut batch = vec![waiting.recv().ok()?];
    let deadline = Instant::now() + window;
    let wanted = capacity.min(share());
    while batch.len() < wanted {
        if let Ok(job) = waiting.try_recv() {
            batch.push(job);
            continue;
        }
        let now = Instant::now();
        if now >= deadline {
            break;
        }
        match waiting.recv_timeout(deadline - now) {
            Ok(job) => batch.push(job),
            Err(_) => break,
        }
    }
    Some(batch)
}

/// One forward for the batch, each answer to its connection. A panic in the model is
/// answered as an error to the batch's requests; the thread serves on.
fn answer(policy: &ServedPolicy, batch: Vec<Job>) {
    let started = Instant::now();
    let mut rngs: Vec<ChaCha8Rng> = batch.iter().map(|j| j.rng.clone()).collect();
    let results = catch_unwind(AssertUnwindSafe(|| {
        let requests: Vec<&ParsedRequest> = batch.iter().map(|j| &j.request).collect();
        policy.infer_batch(&requests, &mut rngs)
    }));
    let infer_ms = started.elapsed().as_secs_f64() * 1e3;
    let batch_size = batch.len();
    let mut results = match results {
        Ok(results) => results,
        Err(_) => {
            (0..batch_size).map(|_| Err(RequestError("inference failed inside the model".into()))).collect()
        }
    };
    for (job, rng) in batch.into_iter().zip(rngs).rev() {
        let result = results.pop().unwrap_or_else(|| Err(RequestError("no answer was produced".into())));
        let queue_ms = started.duration_since(job.handed_over).as_secs_f64() * 1e3;
        // A connection that went away while waiting needs no answer.
        let _ = job.reply.send(Answer { result, rng, queue_ms, infer_ms, batch_size });
    }
}
