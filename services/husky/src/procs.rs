//! `husky controller` and `husky plant-sim`: the two processes of the stack, as subcommands.
//!
//! Both take `--config FILE` (laid over the compiled-in defaults), `--prefix` (the iceoryx2
//! prefix, over `ipc.prefix`) and `--lockstep`. `husky plant-sim` writes its pid to
//! [`plant_pid_file`] while it runs: `husky swap --to none` stops it through that file.

use std::path::{Path, PathBuf};

use husky_config::Config;

/// Options every process and operator command shares.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Common {
    /// Configuration file laid over the compiled-in defaults.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    /// iceoryx2 resource prefix, over `ipc.prefix` (processes with different prefixes never
    /// see each other; tests use one each).
    #[arg(long)]
    pub prefix: Option<String>,
}

impl Common {
    /// The effective configuration, or one line saying what is wrong.
    pub fn load(&self) -> Result<Config, String> {
        let mut c = Config::load(self.config.as_deref()).map_err(|e| e.to_string())?;
        if let Some(p) = &self.prefix {
            c.ipc.prefix = p.clone();
        }
        Ok(c)
    }

    /// The same options as command-line arguments for a child process.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(c) = &self.config {
            a.push("--config".into());
            a.push(c.display().to_string());
        }
        if let Some(p) = &self.prefix {
            a.push("--prefix".into());
            a.push(p.clone());
        }
        a
    }
}

/// Arguments of `husky controller` and `husky plant-sim`.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    #[command(flatten)]
    /// `--config` and `--prefix`.
    pub common: Common,
    /// Lockstep with the other process (events) instead of the 2 kHz real-time cycle.
    #[arg(long)]
    pub lockstep: bool,
}

/// Where `husky plant-sim` under `prefix` writes its pid: `$XDG_RUNTIME_DIR` (or /tmp)
/// `/husky-<prefix>plant-sim.pid`.
pub fn plant_pid_file(prefix: &str) -> PathBuf {
    let dir = std::env::var_os("XDG_RUNTIME_DIR")
        .map(PathBuf::from)
        .filter(|d| d.is_dir())
        .unwrap_or_else(std::env::temp_dir);
    dir.join(format!("husky-{prefix}plant-sim.pid"))
}

/// Removes the pid file when dropped (only if it still names this process).
struct PidFile(PathBuf);

impl PidFile {
    fn create(path: &Path) -> std::io::Result<Self> {
        std::fs::write(path, format!("{}\n", std::process::id()))?;
        Ok(Self(path.to_path_buf()))
    }
}

impl Drop for PidFile {
    fn drop(&mut self) {
        let mine = std::fs::read_to_string(&self.0)
            .ok()
            .and_then(|s| s.trim().parse::<u32>().ok())
            == Some(std::process::id());
        if mine {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

fn start(name: &str, args: &ProcessArgs) -> Result<Config, String> {
    let config = args.common.load()?;
    husky_runtime::init_tracing(&config.logging).map_err(|e| format!("husky {name}: {e}"))?;
    Ok(config)
}

/// `husky controller`: exit code 0 after a clean stop, 1 when it cannot start.
pub fn controller(args: &ProcessArgs) -> std::process::ExitCode {
    let config = match start("controller", args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            return std::process::ExitCode::from(2);
        }
    };
    let opts = husky_controller::process::Options {
        lockstep: args.lockstep,
    };
    match husky_controller::process::run(&config, opts) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("husky controller: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// `husky plant-sim`: exit code 0 after a clean stop, 1 when it cannot start (another plant).
pub fn plant_sim(args: &ProcessArgs) -> std::process::ExitCode {
    let config = match start("plant-sim", args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            return std::process::ExitCode::from(2);
        }
    };
    let opts = husky_plant_sim::process::Options {
        lockstep: args.lockstep,
    };
    let pid_path = plant_pid_file(&config.ipc.prefix);
    let mut pid_file = None;
    let r = husky_plant_sim::process::run_with(&config, opts, || {
        // Only once the channels are ours: a refused second plant must not overwrite it.
        match PidFile::create(&pid_path) {
            Ok(p) => pid_file = Some(p),
            Err(e) => tracing::warn!("cannot write {}: {e}", pid_path.display()),
        }
    });
    drop(pid_file);
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("husky plant-sim: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
