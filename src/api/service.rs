//! The inference handle both front ends share: the loaded flow and fusion ([`Engine`]),
//! a fixed pool of worker threads fed by a bounded queue ([`Inference`]), deadlines, and
//! panic isolation. The async runtime only parses and waits; every decode, estimate and
//! encode runs on a worker.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::Limits;
use super::config::FlowBackend;
use super::convert::{AnsweredTarget, FlowChoice, Prepared, ServiceTimings, answer_target};
use super::metrics::Metrics;
use crate::error::{Error, Result};
use crate::flow::FlowEstimator;
use crate::flow::builtin::{BuiltinFlow, Preset};
use crate::flow::supplied::SuppliedFlows;
use crate::fusion::{FusionMode, Fusions};
use crate::pipeline::{self, Request, Stop};
use crate::select::ScenePreset;

/// What a worker runs requests with: the flows, the fusions and the limits.
pub struct Engine {
    /// The server's flow (from `--flow`, `--flow-preset`, `--flow-model`).
    pub default_flow: Box<dyn FlowEstimator>,
    pub default_backend: FlowBackend,
    pub default_preset: Preset,
    /// The built-in flow at each preset, for requests that ask for another one.
    builtin: Vec<(Preset, Box<dyn FlowEstimator>)>,
    pub fusions: Fusions,
    pub limits: Limits,
    /// Loaded model files (flow, fusion), for `Info`.
    pub models: Vec<String>,
}

impl Engine {
    pub fn new(default_flow: Box<dyn FlowEstimator>, default_backend: FlowBackend, default_preset: Preset, fusions: Fusions, limits: Limits, models: Vec<String>) -> Engine {
        let builtin = Preset::ALL.into_iter().map(|p| (p, Box::new(BuiltinFlow::new(p)) as Box<dyn FlowEstimator>)).collect();
        Engine { default_flow, default_backend, default_preset, builtin, fusions, limits, models }
    }

    /// The flow a request asked for: a preset alone means the builtin flow, nothing at all
    /// the server's default; the server's own estimator serves whatever matches it. A
    /// `&Box`: the box is the sized `FlowProvider` the pipeline takes.
    #[allow(clippy::borrowed_box)]
    pub fn flow_for(&self, choice: &FlowChoice) -> Result<&Box<dyn FlowEstimator>> {
        let backend = choice.backend.unwrap_or(if choice.preset.is_some() { FlowBackend::Builtin } else { self.default_backend });
        match backend {
            FlowBackend::Onnx if choice.preset.is_some() => {
                Err(Error::invalid("options.flow_preset", "presets are for the builtin flow backend, not onnx"))
            }
            FlowBackend::Onnx if self.default_backend == FlowBackend::Onnx => Ok(&self.default_flow),
            FlowBackend::Onnx => Err(Error::invalid(
                "options.flow_backend",
                "onnx flow was asked for but no flow model is loaded (start the server with --flow onnx --flow-model M)",
            )),
            FlowBackend::Builtin => {
                let preset = choice.preset.unwrap_or(self.default_preset);
                if self.default_backend == FlowBackend::Builtin && preset == self.default_preset {
                    Ok(&self.default_flow)
                } else {
                    Ok(&self.builtin.iter().find(|(q, _)| *q == preset).expect("every preset").1)
                }
            }
        }
    }

    /// Runs the pipeline on a decoded request: the client's flows where it sent them, the
    /// asked-for flow for the other pairs; each target is answered (summarised and encoded)
    /// as soon as it is fused, and its maps go.
    pub fn estimate(&self, prepared: &mut Prepared, stop: Stop) -> Result<Vec<AnsweredTarget>> {
        let estimator = self.flow_for(&prepared.flow)?;
        let flows = SuppliedFlows::new(std::mem::take(&mut prepared.supplied), estimator);
        let request = Request {
            frames: &prepared.frames,
            targets: prepared.targets.as_deref(),
            options: &prepared.options,
            external: &prepared.external,
            stop,
        };
        pipeline::estimate_each(&request, &flows, &self.fusions, |r| answer_target(&r, &prepared.frames, &prepared.output))
    }

    /// One small estimate through the loaded flow and fusion: a 64 x 48 synthetic room,
    /// three frames.
    pub fn warm_up(&self) -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (frames, _) = crate::eval::fusion_data::synthetic_sequence(&mut rng, ScenePreset::Indoor, 64, 48, 3);
        let options = pipeline::Options { scene: ScenePreset::Indoor, ..pipeline::Options::default() };
        let external = Default::default();
        let request = Request { frames: &frames, targets: None, options: &options, external: &external, stop: Default::default() };
        let results = pipeline::estimate(&request, &self.default_flow, &self.fusions)?;
        if results.is_empty() {
            return Err(Error::Internal("warm-up produced no result".into()));
        }
        Ok(())
    }

    pub fn default_fusion(&self) -> FusionMode {
        self.fusions.default_mode()
    }
}

/// What a job learns when a worker picks it up.
#[derive(Clone, Copy)]
pub struct JobContext<'a> {
    /// Time spent waiting in the queue, ms.
    pub queue_ms: f64,
    /// When the pipeline stops computing: the job's deadline, or its caller gone.
    pub stop: Stop<'a>,
}

type Job = Box<dyn FnOnce(&Engine) + Send>;

/// The inference handle: submit a job, get its result or a clear refusal.
pub struct Inference {
    engine: Arc<Engine>,
    sender: Mutex<Option<SyncSender<Job>>>,
    workers: Mutex<Vec<JoinHandle<()>>>,
    /// Exponential moving average of a job's run time, microseconds (for Retry-After).
    average_us: Arc<AtomicU64>,
    metrics: Arc<Metrics>,
    /// The requests the service holds at once, `workers + queue` ([`Inference::hold`]).
    places: Arc<Semaphore>,
}

/// A place among those the service holds at once (a request's among `workers + queue`,
/// a Track stream's among `--max-track-streams`); free when dropped.
pub type Place = OwnedSemaphorePermit;

impl Inference {
    /// Starts `engine.limits.workers` worker threads behind a queue of
    /// `engine.limits.queue` places.
    pub fn start(engine: Engine, metrics: Arc<Metrics>) -> Result<Arc<Inference>> {
        let limits = engine.limits;
        let engine = Arc::new(engine);
        let (sender, receiver) = sync_channel::<Job>(limits.queue);
        let receiver = Arc::new(Mutex::new(receiver));
        let workers = (0..limits.workers)
            .map(|i| {
                let (engine, receiver) = (engine.clone(), receiver.clone());
                std::thread::Builder::new()
                    .name(format!("flowdepth-worker-{i}"))
                    .spawn(move || worker(&engine, &receiver))
                    .map_err(|e| Error::Internal(format!("cannot start a worker thread: {e}")))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Arc::new(Inference {
            engine,
            sender: Mutex::new(Some(sender)),
            workers: Mutex::new(workers),
            average_us: Arc::new(AtomicU64::new(200_000)),
            metrics,
            places: Arc::new(Semaphore::new(limits.workers + limits.queue)),
        }))
    }

    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    pub fn limits(&self) -> &Limits {
        &self.engine.limits
    }

    /// Takes a place for a request before its body is read (REST) or decoded (gRPC), so
    /// that at most `workers + queue` bodies are held at once, whatever the number of
    /// clients: with none free it is [`Error::Overloaded`] at once, as a full queue is.
    pub fn hold(&self) -> Result<Place> {
        self.places.clone().try_acquire_owned().map_err(|_| self.overloaded())
    }

    /// Runs `f` on a worker by `deadline`. A full queue is [`Error::Overloaded`] at once; a
    /// job still waiting at its deadline is dropped unrun; a panic in `f` is
    /// [`Error::Internal`] for this job only.
    pub async fn run<T, F>(&self, deadline: Instant, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: for<'a> FnOnce(&Engine, JobContext<'a>) -> Result<T> + Send + 'static,
    {
        let (tx, rx) = tokio::sync::oneshot::channel::<Result<T>>();
        let enqueued = Instant::now();
        let (average_us, metrics) = (self.average_us.clone(), self.metrics.clone());
        let job: Job = Box::new(move |engine: &Engine| {
            let waited = enqueued.elapsed();
            metrics.observe_stage("queue", waited);
            metrics.queue_depth.dec();
            // A closed channel: the caller gave up (its deadline passed or it went away).
            let gone = || tx.is_closed();
            let result = if gone() {
                metrics.abandoned.inc();
                None
            } else if Instant::now() >= deadline {
                Some(Err(Error::DeadlineExceeded(format!("the request waited {:.0} ms in the queue, past its deadline", waited.as_secs_f64() * 1e3))))
            } else {
                let started = Instant::now();
                let ctx = JobContext { queue_ms: waited.as_secs_f64() * 1e3, stop: Stop { deadline: Some(deadline), abandoned: Some(&gone) } };
                let r = catch_unwind(AssertUnwindSafe(|| f(engine, ctx))).unwrap_or_else(|panic| {
                    let what = panic
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "unknown panic".into());
                    tracing::error!(panic = %what, "a request panicked; it gets INTERNAL, the server goes on");
                    metrics.panics.inc();
                    Err(Error::Internal(format!("the request failed unexpectedly ({what})")))
                });
                let us = started.elapsed().as_micros() as u64;
                let old = average_us.load(Ordering::Relaxed);
                average_us.store((old * 7 + us) / 8, Ordering::Relaxed);
                if matches!(r, Err(Error::Cancelled(_))) {
                    metrics.abandoned.inc();
                }
                Some(r)
            };
            if let Some(r) = result {
                let _ = tx.send(r);
            }
        });
        let sender = self.sender.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let Some(sender) = sender else {
            return Err(Error::Unavailable("the server is shutting down".into()));
        };
        self.metrics.queue_depth.inc();
        match sender.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.metrics.queue_depth.dec();
                return Err(self.overloaded());
            }
            Err(TrySendError::Disconnected(_)) => {
                self.metrics.queue_depth.dec();
                return Err(Error::Unavailable("the server is shutting down".into()));
            }
        }
        let timeout = tokio::time::timeout_at(deadline.into(), rx).await;
        match timeout {
            Ok(Ok(result)) => result,
            Ok(Err(_)) => Err(Error::Internal("the worker dropped the request".into())),
            Err(_) => Err(Error::DeadlineExceeded(format!(
                "no result within {:.0} ms",
                deadline.saturating_duration_since(enqueued).as_secs_f64() * 1e3
            ))),
        }
    }

    fn overloaded(&self) -> Error {
        let limits = self.limits();
        let average = self.average_us.load(Ordering::Relaxed) as f64 / 1e6;
        let wait = (limits.queue + limits.workers) as f64 * average / limits.workers as f64;
        Error::Overloaded {
            message: format!("all {} workers are busy and the queue of {} is full", limits.workers, limits.queue),
            retry_after_s: wait.ceil().max(1.0) as u64,
        }
    }

    /// Stops taking jobs; the queued and running ones still finish. Waits for the workers
    /// up to `timeout`; true when they all finished.
    pub fn shutdown(&self, timeout: Duration) -> bool {
        self.sender.lock().unwrap_or_else(|p| p.into_inner()).take();
        let started = Instant::now();
        while started.elapsed() < timeout {
            let workers = self.workers.lock().unwrap_or_else(|p| p.into_inner());
            if workers.iter().all(|w| w.is_finished()) {
                return true;
            }
            drop(workers);
            std::thread::sleep(Duration::from_millis(10));
        }
        false
    }
}

fn worker(engine: &Engine, receiver: &Mutex<Receiver<Job>>) {
    loop {
        let job = {
            let receiver = receiver.lock().unwrap_or_else(|p| p.into_inner());
            receiver.recv()
        };
        match job {
            Ok(job) => job(engine),
            Err(_) => return,
        }
    }
}

/// A finished estimate, for a front end to turn into its response (on the worker).
pub struct Estimated {
    pub prepared: Prepared,
    pub targets: Vec<AnsweredTarget>,
    pub timings: ServiceTimings,
}

/// The whole of one estimate on a worker: `parse` (the transport's body into the neutral
/// input), decode and validate, the pipeline, encode, then `respond` (the transport's
/// response); each stage timed into the metrics and the response's timings.
pub fn estimate_job<R>(
    engine: &Engine,
    ctx: JobContext,
    metrics: &Metrics,
    parse: impl FnOnce() -> Result<super::convert::EstimateInput>,
    respond: impl FnOnce(Estimated) -> Result<R>,
) -> Result<R> {
    use super::convert::prepare;
    use crate::pipeline::ms_since;
    let started = Instant::now();
    let mut timings = ServiceTimings { queue_ms: ctx.queue_ms, ..ServiceTimings::default() };
    let mut prepared = prepare(parse()?, &engine.limits)?;
    timings.decode_ms = ms_since(started);
    metrics.observe_stage_ms("decode", timings.decode_ms);
    let targets = engine.estimate(&mut prepared, ctx.stop)?;
    timings.add_targets(&targets);
    metrics.observe_core(&timings);
    // The response's encode time is its targets' encoding; the metrics' also counts the
    // response's making (`respond`).
    timings.total_ms = ctx.queue_ms + ms_since(started);
    let (encoded_ms, responding) = (timings.encode_ms, Instant::now());
    let response = respond(Estimated { prepared, targets, timings })?;
    metrics.observe_stage_ms("encode", encoded_ms + ms_since(responding));
    Ok(response)
}
