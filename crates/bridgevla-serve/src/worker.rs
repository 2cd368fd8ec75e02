//! The one loaded model, shared by every client through a bounded queue. The worker takes
//! the first waiting request, waits up to `max_wait_ms` for more (up to `max_batch`), and
//! runs them as one batch ([`Policy::act_batch`]). A full queue is answered "busy" at once.

use crate::answer::{policy_error, prediction_reply};
use crate::codec::{ErrorKind, WireError};
use crate::message::{ObservationMessage, encode_error};
use bridgevla_policy::Policy;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// One decoded observation waiting for the model, and where its reply goes.
struct Job {
    observation: ObservationMessage,
    queued: Instant,
    reply: oneshot::Sender<Vec<u8>>,
}

/// The sending side of the queue, cloned into every connection.
#[derive(Clone)]
pub struct Queue {
    jobs: SyncSender<Job>,
}

impl Queue {
    /// Starts the worker thread that owns `policy`.
    pub fn start(policy: Policy, capacity: usize, max_batch: usize, max_wait: Duration) -> Self {
        let (jobs, rx) = sync_channel(capacity);
        std::thread::spawn(move || run(&policy, &rx, max_batch, max_wait));
        Self { jobs }
    }

    /// Queues an observation; the reply bytes arrive on the returned channel. A full
    /// queue is an error reply at once.
    pub fn submit(
        &self,
        observation: ObservationMessage,
    ) -> Result<oneshot::Receiver<Vec<u8>>, Vec<u8>> {
        let (reply, rx) = oneshot::channel();
        let job = Job {
            observation,
            queued: Instant::now(),
            reply,
        };
        match self.jobs.try_send(job) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(encode_error(&WireError::new(
                ErrorKind::Busy,
                "the server's queue is full; retry shortly",
            ))),
            Err(TrySendError::Disconnected(_)) => Err(encode_error(&WireError::new(
                ErrorKind::Policy,
                "the model worker has stopped",
            ))),
        }
    }
}

fn run(policy: &Policy, rx: &Receiver<Job>, max_batch: usize, max_wait: Duration) {
    while let Ok(first) = rx.recv() {
        let deadline = Instant::now() + max_wait;
        let mut batch = vec![first];
        while batch.len() < max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(job) => batch.push(job),
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
            }
        }
        run_batch(policy, batch);
    }
}

/// A job whose observation has gone to the policy: what its reply still needs.
struct Pending {
    heatmaps: bool,
    queued: Instant,
    reply: oneshot::Sender<Vec<u8>>,
}

fn run_batch(policy: &Policy, batch: Vec<Job>) {
    use rayon::prelude::*;
    let started = Instant::now();
    // Fusing each request's cameras is per request: in parallel, off the connections.
    let prepared: Vec<_> = batch
        .into_par_iter()
        .map(|job| {
            let pending = Pending {
                heatmaps: job.observation.return_heatmaps,
                queued: job.queued,
                reply: job.reply,
            };
            (job.observation.into_request(), pending)
        })
        .collect();
    let mut ready = Vec::new();
    let mut waiting = Vec::new();
    for (request, pending) in prepared {
        match request {
            Ok(r) => {
                ready.push(r);
                waiting.push(pending);
            }
            Err(e) => {
                let _ = pending.reply.send(encode_error(&e));
            }
        }
    }
    let predictions = policy.act_batch(ready);
    let infer_ms = started.elapsed().as_secs_f64() * 1e3;
    for (job, prediction) in waiting.into_iter().zip(predictions) {
        let queue_ms = started.duration_since(job.queued).as_secs_f64() * 1e3;
        let bytes = match prediction {
            Ok(p) => prediction_reply(&p, job.heatmaps, infer_ms, queue_ms),
            Err(e) => encode_error(&policy_error(e)),
        };
        // A client that left costs nothing: its reply is dropped.
        let _ = job.reply.send(bytes);
    }
}
