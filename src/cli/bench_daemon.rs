//! `skinrig bench daemon`: the daemon's overhead. The same session by the library call the
//! CLI makes and through the daemon's API (a client posting it and polling its state every
//! `--poll-ms`, as `skinrig ctl start --wait` does), alternately, in one run.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

#[derive(Debug, Args)]
pub struct BenchDaemonArgs {
    /// Session config. Default: the embedded simulated rig.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Sessions each way.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// The client's polling interval, ms.
    #[arg(long, default_value_t = 50)]
    pub poll_ms: u64,
    /// Print a Markdown table.
    #[arg(long)]
    pub markdown: bool,
}

#[cfg(not(feature = "daemon"))]
pub fn run(_a: BenchDaemonArgs) -> Result<()> {
    anyhow::bail!("the daemon is not in this build (rebuild with cargo feature `daemon`)")
}

#[cfg(feature = "daemon")]
pub fn run(a: BenchDaemonArgs) -> Result<()> {
    use anyhow::{ensure, Context};
    use skinrig::session::SessionConfig;

    ensure!(a.runs >= 1, "--runs must be at least 1");
    let cfg = match &a.config {
        Some(p) => SessionConfig::from_file(p)?,
        None => SessionConfig::embedded_default()?,
    };
    ensure!(
        !skinrig::rig::needs_window_host(&cfg.rig),
        "bench daemon runs rigs without the projector window"
    );
    let root = std::env::temp_dir().join(format!("skinrig-bench-daemon-{}", std::process::id()));
    std::fs::create_dir_all(&root).with_context(|| format!("cannot make {}", root.display()))?;
    let result = measure(&a, &cfg, &root);
    if let Err(e) = std::fs::remove_dir_all(&root) {
        tracing::warn!("cannot remove {}: {e}", root.display());
    }
    result
}

#[cfg(feature = "daemon")]
fn measure(
    a: &BenchDaemonArgs,
    cfg: &skinrig::session::SessionConfig,
    root: &std::path::Path,
) -> Result<()> {
    use std::fmt::Write as _;
    use std::os::unix::fs::PermissionsExt;
    use std::time::{Duration, Instant};

    use anyhow::{bail, ensure, Context};
    use indicatif::ProgressBar;

    let run_dir = root.join("run");
    std::fs::create_dir(&run_dir)?;
    std::fs::set_permissions(&run_dir, std::fs::Permissions::from_mode(0o700))?;
    let socket = run_dir.join("d.sock");
    let settings = skinrig::daemon::DaemonSettings {
        socket: socket.clone(),
        root: root.join("daemon"),
        config: cfg.clone(),
        max_body_bytes: 1 << 20,
    };
    // The daemon lives until the process exits.
    std::thread::spawn(move || skinrig::daemon::run(settings));
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::os::unix::net::UnixStream::connect(&socket).is_err() {
        ensure!(
            Instant::now() < deadline,
            "the daemon did not listen in 30 s"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut rows = vec![vec![
        "run".to_string(),
        "CLI s".into(),
        "daemon s".into(),
        "daemon / CLI".into(),
    ]];
    let (mut cli, mut api) = (Vec::new(), Vec::new());
    for i in 0..a.runs {
        let t = Instant::now();
        skinrig::session::run_session(cfg, &root.join(format!("cli-{i}")), &ProgressBar::hidden())
            .context("the CLI's session")?;
        let cli_s = t.elapsed().as_secs_f64();

        let t = Instant::now();
        let name = format!("bench-{i}");
        let body = serde_json::json!({ "name": name }).to_string();
        let (code, text) = super::daemon::request(&socket, "POST", "/sessions", Some(&body))?;
        ensure!(code == 201, "POST /sessions: {code} {text}");
        loop {
            let (code, text) =
                super::daemon::request(&socket, "GET", &format!("/sessions/{name}"), None)?;
            let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
            match v["state"].as_str() {
                Some("running") | Some("waiting") if code == 200 => {
                    std::thread::sleep(Duration::from_millis(a.poll_ms))
                }
                Some("complete") => break,
                _ => bail!("the daemon's session: {code} {text}"),
            }
        }
        let api_s = t.elapsed().as_secs_f64();
        rows.push(vec![
            (i + 1).to_string(),
            format!("{cli_s:.3}"),
            format!("{api_s:.3}"),
            format!("{:.3}", api_s / cli_s),
        ]);
        cli.push(cli_s);
        api.push(api_s);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (c, d) = (median(&mut cli), median(&mut api));
    rows.push(vec![
        "median".into(),
        format!("{c:.3}"),
        format!("{d:.3}"),
        format!("{:.3}", d / c),
    ]);
    let mut o = String::new();
    writeln!(
        o,
        "daemon overhead: the same session {} times each way, alternately (poll every {} ms)",
        a.runs, a.poll_ms
    )?;
    super::model::print_table(&mut o, &rows, a.markdown)?;
    super::model::emit(&o)
}
