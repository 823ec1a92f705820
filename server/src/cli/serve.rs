//! `fibvla serve`: the config file, then flags and environment variables.

use anyhow::{Context, Result};
use clap::Args;
use fibvla::config::ServerConfig;
use fibvla::serve::RunningServer;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// A TOML config (default: the embedded configs/default.toml).
    #[arg(long, env = "FIBVLA_CONFIG")]
    pub config: Option<PathBuf>,
    /// A LeRobot pi0 / FibVLA checkpoint directory.
    #[arg(long, env = "FIBVLA_CHECKPOINT")]
    pub checkpoint: Option<String>,
    /// A tokenizer.json to use instead of the checkpoint's own.
    #[arg(long, env = "FIBVLA_TOKENIZER")]
    pub tokenizer: Option<String>,
    /// Inference device: cpu, cuda or cuda:N (CUDA builds only).
    #[arg(long, env = "FIBVLA_DEVICE")]
    pub device: Option<String>,
    /// gRPC HOST:PORT ("" disables).
    #[arg(long, env = "FIBVLA_GRPC_ADDR")]
    pub grpc_addr: Option<String>,
    /// HTTP HOST:PORT: health, metrics, dashboard ("" disables).
    #[arg(long, env = "FIBVLA_HTTP_ADDR")]
    pub http_addr: Option<String>,
    /// openpi websocket HOST:PORT ("" disables).
    #[arg(long, env = "FIBVLA_OPENPI_ADDR")]
    pub openpi_addr: Option<String>,
    /// Zenoh endpoint(s) to listen on, e.g. tcp/127.0.0.1:7447 (comma-separated).
    #[arg(long, env = "FIBVLA_ZENOH_LISTEN", value_delimiter = ',')]
    pub zenoh_listen: Option<Vec<String>>,
    /// Zenoh router(s) or peer(s) to connect to (comma-separated).
    #[arg(long, env = "FIBVLA_ZENOH_CONNECT", value_delimiter = ',')]
    pub zenoh_connect: Option<Vec<String>>,
    /// Zenoh mode: peer or client.
    #[arg(long, env = "FIBVLA_ZENOH_MODE")]
    pub zenoh_mode: Option<String>,
    /// Disable the Zenoh transport.
    #[arg(long, env = "FIBVLA_NO_ZENOH")]
    pub no_zenoh: bool,
    /// Zenoh fleet mode: one replica of several behind Zenoh routers.
    #[arg(long, env = "FIBVLA_ZENOH_FLEET")]
    pub zenoh_fleet: bool,
    /// Zenoh fleet: a drain moves the Zenoh sessions to other replicas.
    #[arg(long, env = "FIBVLA_ZENOH_HANDOFF")]
    pub zenoh_handoff: bool,
    /// L: actions executed per chunk.
    #[arg(long, env = "FIBVLA_EXECUTE_STEPS")]
    pub execute_steps: Option<u32>,
    /// Scale of the sampler's starting noise (0: deterministic), over the
    /// checkpoint's `noise_scale`.
    #[arg(long, env = "FIBVLA_NOISE_SCALE")]
    pub noise_scale: Option<f32>,
    /// Largest batch per model call.
    #[arg(long, env = "FIBVLA_MAX_BATCH")]
    pub max_batch: Option<usize>,
    /// Hold every model answer back this many ms, to emulate a bigger
    /// model's latency with a small one (latency sweeps, tests).
    #[arg(long, env = "FIBVLA_INJECT_LATENCY_MS")]
    pub inject_latency_ms: Option<f64>,
    /// Turn the history caches off (recompute every frame: for comparisons).
    #[arg(long, env = "FIBVLA_NO_CACHE")]
    pub no_cache: bool,
    /// API key(s) every transport requires (comma-separated).
    #[arg(
        long,
        env = "FIBVLA_API_KEYS",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub api_key: Option<Vec<String>>,
    /// Log format: text or json.
    #[arg(long, env = "FIBVLA_LOG_FORMAT")]
    pub log_format: Option<String>,
    /// Log filter, e.g. info or fibvla=debug.
    #[arg(long, env = "FIBVLA_LOG")]
    pub log_level: Option<String>,
    /// This replica's name in a fleet (default: the host name).
    #[arg(long, env = "FIBVLA_REPLICA")]
    pub replica: Option<String>,
    /// Seconds a SIGTERM waits for the open sessions to close (no new
    /// ones meanwhile) before stopping.
    #[arg(long, env = "FIBVLA_DRAIN_TIMEOUT_S")]
    pub drain_timeout_s: Option<f64>,
    /// On SIGTERM, hand the open sessions through this balancer
    /// (http://HOST:PORT) to other replicas instead of waiting for them.
    #[arg(long, env = "FIBVLA_HANDOFF_TO")]
    pub handoff_to: Option<String>,
}

impl ServeArgs {
    /// The config file with every given flag applied.
    pub fn config(&self) -> Result<ServerConfig> {
        let mut c = ServerConfig::load(self.config.as_ref()).map_err(anyhow::Error::msg)?;
        if let Some(v) = &self.checkpoint {
            c.model.checkpoint = v.clone();
        }
        if let Some(v) = &self.device {
            c.model.device = v.clone();
        }
        if let Some(v) = &self.tokenizer {
            c.model.tokenizer = v.clone();
        }
        if let Some(v) = &self.grpc_addr {
            c.grpc.listen = v.clone();
        }
        if let Some(v) = &self.http_addr {
            c.http.listen = v.clone();
        }
        if let Some(v) = &self.openpi_addr {
            c.openpi.listen = v.clone();
        }
        if let Some(v) = &self.zenoh_listen {
            c.zenoh.listen = v.iter().filter(|s| !s.is_empty()).cloned().collect();
        }
        if let Some(v) = &self.zenoh_connect {
            c.zenoh.connect = v.iter().filter(|s| !s.is_empty()).cloned().collect();
        }
        if let Some(v) = &self.zenoh_mode {
            c.zenoh.mode = v.clone();
        }
        if self.no_zenoh {
            c.zenoh.enabled = false;
        }
        if self.zenoh_fleet {
            c.zenoh.fleet = true;
        }
        if self.zenoh_handoff {
            c.zenoh.handoff = true;
        }
        if let Some(v) = self.execute_steps {
            c.engine.execute_steps = Some(v);
        }
        if let Some(v) = self.noise_scale {
            c.engine.noise_scale = Some(v);
        }
        if let Some(v) = self.max_batch {
            c.engine.max_batch = v;
        }
        if let Some(v) = self.inject_latency_ms {
            c.engine.inject_latency_ms = v;
        }
        if self.no_cache {
            c.engine.cache = false;
        }
        if let Some(v) = &self.api_key {
            c.auth.api_keys = v.clone();
        }
        if let Some(v) = &self.log_format {
            c.log.format = v.clone();
        }
        if let Some(v) = &self.log_level {
            c.log.level = v.clone();
        }
        if let Some(v) = &self.replica {
            c.fleet.replica = v.clone();
        }
        if let Some(v) = self.drain_timeout_s {
            c.fleet.drain_timeout_s = v;
        }
        if let Some(v) = &self.handoff_to {
            c.fleet.handoff_to = v.clone();
        }
        c.validate().map_err(anyhow::Error::msg)?;
        Ok(c)
    }
}

fn init_logging(format: &str, level: &str) -> Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_new(level)
        .with_context(|| format!("log level {level:?}"))?;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false);
    let result = if format == "json" {
        builder.json().with_current_span(true).try_init()
    } else {
        builder.try_init()
    };
    result.map_err(|e| anyhow::anyhow!("cannot initialise logging: {e}"))
}

/// Resolves on Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

pub fn run(args: ServeArgs) -> Result<()> {
    let config = args.config()?;
    init_logging(&config.log.format, &config.log.level)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("fibvla-io")
        .build()?;
    rt.block_on(async move {
        let server = RunningServer::start(config.clone()).await?;
        let info = server.engine.info().clone();
        let gemm = fibvla::model::layers::gemm_kernels_name();
        tracing::info!(
            checkpoint = %server.checkpoint.display(),
            model = %info.model,
            cameras = ?info.cameras,
            sampling = %info.sampling_scheme,
            offsets = ?info.offsets,
            fusion = %info.fusion,
            execute_steps = info.execute_steps,
            noise_scale = server.engine.noise_scale(),
            kernels = fibvla_kernels::isa().name(),
            gemm,
            "model loaded"
        );
        if let Some(v) = fibvla_kernels::ignored_max_isa() {
            tracing::warn!(
                value = %v,
                "FIBVLA_MAX_ISA is none of avx512f, avx2+fma, baseline (or avx512, avx2): ignored"
            );
        }
        let show = |a: Option<std::net::SocketAddr>| a.map_or("off".to_string(), |a| a.to_string());
        tracing::info!(
            grpc = %show(server.grpc),
            http = %show(server.http),
            openpi = %show(server.openpi),
            zenoh = ?server.zenoh,
            auth = !config.auth.api_keys.is_empty(),
            replica = %config.fleet.replica_name(),
            "listening (gRPC fibvla.v1.Policy, HTTP dashboard and /metrics, openpi websocket, Zenoh prefix {:?})",
            config.zenoh.prefix
        );
        server.run_until(shutdown_signal(), shutdown_signal()).await?;
        tracing::info!("stopped");
        Ok::<(), anyhow::Error>(())
    })
}
