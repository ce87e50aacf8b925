//! dap-server: loads the model, starts the executor lanes, serves gRPC (Planner, health,
//! reflection) and /metrics on its own port.
use std::future::Future;
use std::path::PathBuf;
use std::pin::Pin;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use dap::config::Config;
use dap::engine::{runtime, Model};
use dap::metrics::Metrics;
use dap::proto::planner_server::PlannerServer;
use dap::reload::Reloadable;
use dap::scheduler::{Finishing, Scheduler};
use dap::service::auth::BearerAuth;
use dap::service::transport::{self, ConnectionLimits};
use dap::service::PlannerService;
use tonic::service::interceptor::InterceptedService;
use tonic_health::pb::health_server::{Health, HealthServer};
use tonic_health::pb::{HealthCheckRequest, HealthCheckResponse};
use tonic_health::server::HealthService;

#[derive(Parser, Debug)]
#[command(name = "dap-server", version, about = "Serves the DAP planner over gRPC")]
struct Args {
    /// gRPC listen address, key `addr` [default: 127.0.0.1:50051].
    #[arg(long)]
    addr: Option<String>,
    /// Prometheus /metrics listen address, key `metrics_addr` [default: 127.0.0.1:9090].
    #[arg(long)]
    metrics_addr: Option<String>,
    /// Model directory with manifest.json, key `model_dir` [default: models/dap-small].
    #[arg(long)]
    model_dir: Option<PathBuf>,
    /// TOML configuration file; the environment (DAP_<KEY>, e.g. DAP_SCHEDULER__LANES) overrides
    /// it and flags override both.
    #[arg(long, env = "DAP_CONFIG")]
    config: Option<PathBuf>,
    /// Log format: text or json.
    #[arg(long)]
    log_format: Option<String>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Once both listeners are bound, write their addresses as JSON
    /// (`{"addr": …, "metrics_addr": …, "pid": …}`) to this file, in one step (a rename). With
    /// port 0 in `--addr` or `--metrics-addr` it is how a supervisor learns the ports chosen.
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

fn effective_config(a: &Args) -> Result<Config, String> {
    let mut c = Config::load(a.config.as_deref())?.apply_env()?;
    if let Some(v) = &a.addr {
        c.addr = v.clone();
    }
    if let Some(v) = &a.metrics_addr {
        c.metrics_addr = v.clone();
    }
    if let Some(v) = &a.model_dir {
        c.model_dir = v.clone();
    }
    if let Some(v) = &a.log_format {
        c.log.format = v.clone();
    }
    c.validate()?;
    Ok(c)
}

fn main() -> ExitCode {
    // Before any thread exists, so that every thread allocates from the main arena, which the
    // idle trim gives back in full (src/memory.rs).
    let one_arena = dap::memory::use_one_arena();
    let args = Args::parse();
    let cfg = match effective_config(&args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("dap-server: invalid configuration: {e}");
            return ExitCode::from(2);
        }
    };
    if args.print_config {
        match toml::to_string_pretty(&cfg) {
            Ok(s) => {
                print!("{s}");
                return ExitCode::SUCCESS;
            }
            Err(e) => {
                eprintln!("dap-server: cannot print the configuration: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    dap::telemetry::init(&cfg.log.format);
    tracing::debug!(one_arena, "malloc arenas");
    let rt = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("dap-server: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match rt.block_on(run(cfg, args.ready_file)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e}");
            eprintln!("dap-server: {e}");
            ExitCode::FAILURE
        }
    }
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! { _ = ctrl_c => {}, _ = term.recv() => {} }
            }
            Err(_) => {
                let _ = ctrl_c.await;
            }
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

/// grpc.health.v1.Health as tonic-health serves it, except that a Watch stream ends at the
/// drain: it says NOT_SERVING (unless that was its last word), then ends with UNAVAILABLE
/// (`DRAINING`), so that watchers do not hold the drain open. tonic-health's own Watch never
/// ends.
struct DrainingHealth {
    inner: HealthService,
    drain: tokio::sync::watch::Receiver<bool>,
}

#[tonic::async_trait]
impl Health for DrainingHealth {
    async fn check(
        &self,
        request: tonic::Request<HealthCheckRequest>,
    ) -> Result<tonic::Response<HealthCheckResponse>, tonic::Status> {
        self.inner.check(request).await
    }

    type WatchStream = tokio_stream::wrappers::ReceiverStream<Result<HealthCheckResponse, tonic::Status>>;

    async fn watch(
        &self,
        request: tonic::Request<HealthCheckRequest>,
    ) -> Result<tonic::Response<Self::WatchStream>, tonic::Status> {
        use tokio_stream::StreamExt;
        let mut inner = self.inner.watch(request).await?.into_inner();
        let mut drain = self.drain.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tokio::spawn(async move {
            let not_serving = tonic_health::ServingStatus::NotServing as i32;
            let mut last = None;
            loop {
                tokio::select! {
                    biased;
                    _ = dap::service::drained(&mut drain) => {
                        if last != Some(not_serving) {
                            let _ = tx.send(Ok(HealthCheckResponse { status: not_serving })).await;
                        }
                        let _ = tx.send(Err(tonic::Status::unavailable(dap::service::DRAINING))).await;
                        break;
                    }
                    item = inner.next() => {
                        let Some(item) = item else { break };
                        last = item.as_ref().ok().map(|r| r.status);
                        if tx.send(item).await.is_err() {
                            break;
                        }
                    }
                }
            }
        });
        Ok(tonic::Response::new(tokio_stream::wrappers::ReceiverStream::new(rx)))
    }
}

/// Seconds the probe plans of a reload may take, queue included.
const PROBE_TIMEOUT: Duration = Duration::from_secs(60);

/// Loads `cfg.model_dir` and opens its lanes; Err(outcome label of dap_model_reloads_total, why)
/// when it does not load, breaks the serving contract, or fails its probe plans.
async fn reload(
    current: &Reloadable,
    cfg: &Config,
    finishing: &Finishing,
    metrics: &Arc<Metrics>,
    sessions: &Arc<dap::service::session::Registry>,
) -> Result<PlannerService, (&'static str, String)> {
    let (c, f, m, s) = (cfg.clone(), finishing.clone(), metrics.clone(), sessions.clone());
    let svc = tokio::task::spawn_blocking(move || -> Result<PlannerService, String> {
        let model = Arc::new(Model::load_with(&c.model_dir, c.precision).map_err(|e| e.to_string())?);
        let env = runtime::environment(Some(&c.ort_dylib_path)).map_err(|e| e.to_string())?;
        let scheduler =
            Scheduler::start(model.clone(), env, c.scheduler.clone(), f, m.clone()).map_err(|e| e.to_string())?;
        Ok(PlannerService { model, scheduler, metrics: m, limits: c.limits.clone(), sessions: s })
    })
    .await
    .map_err(|e| e.to_string())
    .and_then(|r| r)
    .map_err(|e| ("load_failed", e))?;
    let checked = match dap::reload::compatible(&current.current().0.model.manifest, &svc.model.manifest) {
        Err(e) => Err(("incompatible", e)),
        Ok(()) => dap::reload::probe(&svc.model, &svc.scheduler, &cfg.limits, PROBE_TIMEOUT)
            .await
            .map_err(|e| ("probe_failed", e)),
    };
    match checked {
        Ok(()) => Ok(svc),
        Err(e) => {
            // A refused model's lanes stop (they serve nothing but the probes).
            svc.scheduler.close();
            Err(e)
        }
    }
}

/// Keeps the Planner's health (and "") NOT_SERVING while no executor lane of the current model
/// takes work (the lane watchdog replaces failed lanes), SERVING again once one does.
async fn lane_health(planner: Reloadable, reporter: tonic_health::server::HealthReporter) {
    let mut serving = true;
    loop {
        let mut ready = planner.current().0.scheduler.ready_lanes();
        let up = *ready.borrow_and_update() > 0;
        if up != serving {
            serving = up;
            if up {
                tracing::info!("an executor lane is ready again: SERVING");
                reporter.set_serving::<PlannerServer<Reloadable>>().await;
                reporter.set_service_status("", tonic_health::ServingStatus::Serving).await;
            } else {
                tracing::error!("no executor lane is ready: NOT_SERVING");
                reporter.set_not_serving::<PlannerServer<Reloadable>>().await;
                reporter.set_service_status("", tonic_health::ServingStatus::NotServing).await;
            }
        }
        // Woken by a change, and now and then to follow a reload to its new lanes.
        let (changed, _) = tokio::join!(
            tokio::time::timeout(Duration::from_millis(500), ready.changed()),
            tokio::time::sleep(Duration::from_millis(20))
        );
        drop(changed);
    }
}

/// Writes the bound addresses to `path` through a temporary file beside it and a rename, so that
/// a reader never sees half of it.
fn write_ready_file(
    path: &std::path::Path,
    addr: std::net::SocketAddr,
    metrics: std::net::SocketAddr,
) -> Result<(), String> {
    let body = serde_json::json!({
        "addr": addr.to_string(),
        "metrics_addr": metrics.to_string(),
        "pid": std::process::id(),
    });
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, format!("{body}\n"))
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| format!("ready file {}: {e}", path.display()))
}

async fn run(cfg: Config, ready_file: Option<PathBuf>) -> Result<(), String> {
    let model = Arc::new(Model::load_with(&cfg.model_dir, cfg.precision).map_err(|e| e.to_string())?);
    let m = &model.manifest;
    let env = runtime::environment(Some(&cfg.ort_dylib_path)).map_err(|e| e.to_string())?;
    let metrics = Arc::new(Metrics::new().map_err(|e| format!("metrics: {e}"))?);
    metrics.set_model(&m.name, &m.version, cfg.precision.name());
    metrics.queue_capacity.set(i64::try_from(cfg.scheduler.max_queue_size).unwrap_or(i64::MAX));
    let finishing = Finishing { post_tune: cfg.post_tune.clone(), candidates: cfg.candidates.clone() };
    let scheduler = Scheduler::start(model.clone(), env, cfg.scheduler.clone(), finishing.clone(), metrics.clone())
        .map_err(|e| e.to_string())?;
    tracing::info!(model = %m.name, version = %m.version, dir = %cfg.model_dir.display(), lanes = cfg.scheduler.lanes, "model loaded");

    let metrics_listener = tokio::net::TcpListener::bind(&cfg.metrics_addr)
        .await
        .map_err(|e| format!("metrics_addr {}: cannot bind: {e}", cfg.metrics_addr))?;
    let metrics_bound = metrics_listener.local_addr().map_err(|e| format!("metrics_addr {}: {e}", cfg.metrics_addr))?;
    let mm = metrics.clone();
    tokio::spawn(async move {
        if let Err(e) = dap::metrics::serve(metrics_listener, mm).await {
            tracing::error!(error = %e, "metrics endpoint stopped");
        }
    });

    let (reporter, _) = tonic_health::server::health_reporter();
    // Reflection in both versions: grpc.reflection.v1, and v1alpha for the clients that speak
    // only that (grpcio-reflection's Python client, several GUI tools).
    let reflect = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(dap::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection = reflect().build_v1().map_err(|e| format!("reflection: {e}"))?;
    let reflection_v1alpha = reflect().build_v1alpha().map_err(|e| format!("reflection v1alpha: {e}"))?;
    let sessions = Arc::new(dap::service::session::Registry::new(&cfg.limits, metrics.open_sessions.clone()));
    let svc = PlannerService {
        model: model.clone(),
        scheduler,
        metrics: metrics.clone(),
        limits: cfg.limits.clone(),
        sessions: sessions.clone(),
    };
    let reloadable = Reloadable::new(svc);
    let health = HealthServer::new(DrainingHealth {
        inner: HealthService::from_health_reporter(reporter.clone()),
        drain: reloadable.draining(),
    });
    // SIGHUP: load cfg.model_dir again, check it against the serving contract, plan probe scenes
    // on its lanes, and only then switch new requests, and the next tick of each open session, to
    // it; accepted ones finish on the old model. Whatever fails is logged and counted, and the
    // current model kept.
    #[cfg(unix)]
    {
        let (planner, cfg, metrics) = (reloadable.clone(), cfg.clone(), metrics.clone());
        let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())
            .map_err(|e| format!("SIGHUP handler: {e}"))?;
        tokio::spawn(async move {
            while hup.recv().await.is_some() {
                let outcome = reload(&planner, &cfg, &finishing, &metrics, &sessions).await;
                let dir = cfg.model_dir.display();
                match &outcome {
                    Ok(svc) => {
                        let mf = &svc.model.manifest;
                        tracing::info!(model = %mf.name, version = %mf.version, %dir, "model reloaded");
                    }
                    Err((why, e)) => {
                        tracing::error!(outcome = why, error = %e, %dir, "model reload refused; keeping the current model")
                    }
                }
                let label = outcome.as_ref().map_or_else(|(why, _)| *why, |_| "ok");
                metrics.reloads.with_label_values(&[label]).inc();
                if let Ok(svc) = outcome {
                    metrics.set_model(&svc.model.manifest.name, &svc.model.manifest.version, cfg.precision.name());
                    planner.switch(svc);
                }
            }
        });
    }
    let max = cfg.limits.max_message_bytes;
    // Health stays open; the Planner and reflection need the bearer token when one is set.
    let auth = BearerAuth::from_file(&cfg.auth.token_file)?;
    let planner = InterceptedService::new(
        PlannerServer::new(reloadable.clone()).max_decoding_message_size(max).max_encoding_message_size(max),
        auth.clone(),
    );
    let reflection = InterceptedService::new(reflection, auth.clone());
    let reflection_v1alpha = InterceptedService::new(reflection_v1alpha, auth.clone());
    reporter.set_serving::<PlannerServer<Reloadable>>().await;
    reporter.set_service_status("", tonic_health::ServingStatus::Serving).await;
    let lane_health = tokio::spawn(lane_health(reloadable.clone(), reporter.clone()));

    let t = &cfg.transport;
    let secs = Duration::from_secs_f64;
    let mut builder = tonic::transport::Server::builder()
        .max_concurrent_streams(Some(t.max_concurrent_streams))
        .http2_keepalive_interval(Some(secs(t.http2_keepalive_interval_s)))
        .http2_keepalive_timeout(Some(secs(t.http2_keepalive_timeout_s)))
        .timeout(secs(t.request_timeout_s));
    let tls = dap::service::tls::server_config(&cfg.tls)?;
    let mode = match (&tls, cfg.tls.client_ca.as_os_str().is_empty()) {
        (None, _) => "plaintext",
        (Some(_), true) => "tls",
        (Some(_), false) => "mtls",
    };
    let addr: std::net::SocketAddr = cfg.addr.parse().map_err(|e| format!("addr {}: {e}", cfg.addr))?;
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| format!("addr {addr}: cannot bind: {e}"))?;
    // The bound addresses, which differ from the configured ones where a port is 0.
    let addr = listener.local_addr().map_err(|e| format!("addr {addr}: {e}"))?;
    if let Some(path) = &ready_file {
        write_ready_file(path, addr, metrics_bound)?;
    }
    tracing::info!(%addr, metrics = %metrics_bound, transport = mode, auth = auth.enabled(), max_connections = t.max_connections, "serving");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let router =
        builder.add_service(health).add_service(reflection).add_service(reflection_v1alpha).add_service(planner);
    let limits = ConnectionLimits {
        max_connections: t.max_connections,
        handshake_timeout: secs(t.handshake_timeout_s),
        tcp_keepalive: secs(t.tcp_keepalive_s),
    };
    let shutdown = async {
        let _ = stopped.await;
    };
    // Connections come from transport::incoming (the cap, the handshake deadline, TLS); TCP_NODELAY
    // is set there: without it, Nagle's algorithm and delayed ACKs add ~40 ms to small replies.
    let server: Pin<Box<dyn Future<Output = Result<(), tonic::transport::Error>> + Send>> = match tls {
        None => {
            let conns = transport::incoming(listener, limits, metrics.clone(), |tcp| async move { Ok(tcp) });
            Box::pin(router.serve_with_incoming_shutdown(conns, shutdown))
        }
        Some(acceptor) => {
            let conns = transport::incoming(listener, limits, metrics.clone(), move |tcp| acceptor.clone().accept(tcp));
            Box::pin(router.serve_with_incoming_shutdown(conns, shutdown))
        }
    };
    tokio::pin!(server);
    // Drain: on SIGTERM the Planner reports NOT_SERVING, the listener closes and open connections
    // get GOAWAY (no new RPCs), and every accepted request, queued or decoding, runs to its reply;
    // open PlanStream sessions answer the tick they are working on and end with UNAVAILABLE, and
    // Health.Watch streams say NOT_SERVING and end (DRAINING), so that no stream holds the drain;
    // then the lanes stop. drain.timeout_s bounds the wait.
    tokio::select! {
        r = &mut server => r.map_err(|e| format!("server: {e}"))?,
        _ = shutdown_signal() => {
            tracing::info!(timeout_s = cfg.drain.timeout_s, "shutting down: draining accepted requests");
            lane_health.abort();
            reporter.set_not_serving::<PlannerServer<Reloadable>>().await;
            reloadable.drain();
            let _ = stop.send(());
            match tokio::time::timeout(Duration::from_secs(cfg.drain.timeout_s), &mut server).await {
                Ok(r) => {
                    r.map_err(|e| format!("server: {e}"))?;
                    tracing::info!("drained");
                }
                Err(_) => {
                    tracing::warn!(timeout_s = cfg.drain.timeout_s, "drain timed out; exiting with requests unfinished");
                    reloadable.current().0.scheduler.close();
                    return Err(format!("drain timed out after drain.timeout_s = {} s with requests unfinished", cfg.drain.timeout_s));
                }
            }
        }
    }
    reloadable.current().0.scheduler.close();
    Ok(())
}
