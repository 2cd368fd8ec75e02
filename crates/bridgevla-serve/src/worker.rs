//! The one loaded model, shared by every client through a bounded queue. The worker takes
//! the first waiting request, waits up to `max_wait_ms` for more (up to `max_batch`), and
//! runs them as one batch ([`Policy::act_batch`]). A full queue is answered "busy" at once.

use crate::answer::{error_reply, prediction_reply};
use crate::codec::{ErrorKind, WireError};
use crate::message::{Input, ObservationMessage};
use bridgevla_data::fused_cloud;
use bridgevla_policy::{Policy, Request};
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
            Err(TrySendError::Full(_)) => Err(error_reply(&WireError::new(
                ErrorKind::Busy,
                "the server's queue is full; retry shortly",
            ))),
            Err(TrySendError::Disconnected(_)) => Err(error_reply(&WireError::new(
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

/// The fused cloud of a request (cameras are fused here, off the connection's thread).
fn request(observation: &ObservationMessage) -> Result<Request, WireError> {
    let cloud = match &observation.input {
        Input::Cloud(cloud) => cloud.clone(),
        Input::Cameras(cameras) => {
            let frames: Vec<_> = cameras.iter().map(|(_, c)| c.clone()).collect();
            fused_cloud(&frames).map_err(|e| WireError::new(ErrorKind::BadShape, e.to_string()))?
        }
    };
    Ok(Request {
        cloud,
        instruction: observation.instruction.clone(),
        gripper_open: observation.gripper_open,
    })
}

fn run_batch(policy: &Policy, batch: Vec<Job>) {
    let started = Instant::now();
    let mut ready = Vec::new();
    let mut jobs = Vec::new();
    // Fusing each request's cameras is per request: in parallel.
    let requests: Vec<_> = {
        use rayon::prelude::*;
        batch
            .par_iter()
            .map(|job| request(&job.observation))
            .collect()
    };
    for (job, request) in batch.into_iter().zip(requests) {
        match request {
            Ok(r) => {
                ready.push(r);
                jobs.push(job);
            }
            Err(e) => {
                let _ = job.reply.send(error_reply(&e));
            }
        }
    }
    let predictions = policy.act_batch(ready);
    let infer_ms = started.elapsed().as_secs_f64() * 1e3;
    for (job, prediction) in jobs.into_iter().zip(predictions) {
        let queue_ms = started.duration_since(job.queued).as_secs_f64() * 1e3;
        let bytes = match prediction {
            Ok(p) => prediction_reply(&p, job.observation.return_heatmaps, infer_ms, queue_ms),
            Err(e) => error_reply(&crate::answer::policy_error(e)),
        };
        // A client that left costs nothing: its reply is dropped.
        let _ = job.reply.send(bytes);
    }
}
