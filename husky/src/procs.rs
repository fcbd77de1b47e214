//! `husky controller` and `husky plant-sim`: the two processes of the stack, as subcommands.
//!
//! Both take `--config FILE` (laid over the compiled-in defaults), `--prefix` (the iceoryx2
//! prefix, over `ipc.prefix`), `--lockstep` and `--realtime-required`. `husky plant-sim` writes
//! its pid to [`plant_pid_file`] while it runs (`husky robot-sim` to its own [`pid_file`]):
//! `husky swap` ([`crate::swap`]) finds and stops them through those files.
//!
//! The pid file lives in `$RUNTIME_DIRECTORY` (systemd's `RuntimeDirectory=`, owner-only), else
//! `$XDG_RUNTIME_DIR` (the login session's, owner-only), else the temporary directory, which is
//! shared with every user: there it is created with `O_CREAT | O_EXCL | O_NOFOLLOW`, mode 0600,
//! so a symlink or a file planted by someone else is never written through or trusted. A stale
//! file of our own (a plant that was SIGKILLed) that names no live `husky plant-sim` is
//! replaced. Readers ([`read_pid_file`]) refuse symlinks, anything but a small regular file,
//! and a file owned by another user.

use std::io::Write;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use husky_config::Config;

/// Options every process and operator command shares.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Common {
    /// Configuration file laid over the compiled-in defaults. Repeat it to lay several, in
    /// order: a later file's keys win (`--config husky.toml --config hil.toml`).
    #[arg(long, short, value_name = "FILE")]
    pub config: Vec<PathBuf>,
    /// iceoryx2 resource prefix, over `ipc.prefix` (processes with different prefixes never
    /// see each other; tests use one each).
    #[arg(long)]
    pub prefix: Option<String>,
}

impl Common {
    /// The effective configuration, or one line per problem with its values. For operator
    /// commands (`status`, `top`, `cmd`, `swap`), which start nothing: an operator may not
    /// be able to read, say, the signing key file, and needs no start checks to read a status.
    pub fn load(&self) -> Result<Config, String> {
        let mut c = Config::load(&self.config).map_err(|e| e.to_string())?;
        if let Some(p) = &self.prefix {
            c.ipc.prefix = p.clone();
        }
        Ok(c)
    }

    /// [`Self::load`] plus everything a process refuses at start ([`crate::startcheck`]), for
    /// the processes and `husky run`.
    pub fn load_for_start(&self) -> Result<Config, String> {
        let mut c = crate::startcheck::load(&self.config).map_err(|e| e.to_string())?;
        if let Some(p) = &self.prefix {
            c.ipc.prefix = p.clone();
        }
        Ok(c)
    }

    /// The same options as command-line arguments for a child process.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = Vec::new();
        for c in &self.config {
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
    /// Refuse to start (exit 1) without SCHED_FIFO and locked memory (`realtime.required`).
    #[arg(long)]
    pub realtime_required: bool,
}

/// Prints why process `name` refuses to start: each line as `husky NAME: ...`.
pub fn print_refusal(name: &str, e: &dyn std::fmt::Display) {
    for line in e.to_string().lines() {
        crate::errln!("husky {name}: {line}");
    }
}

/// `--realtime-required` (or `realtime.required`): exit 1 with one line when the process could
/// not have the real time `[realtime]` asks for. Before any channel is opened.
pub fn require_realtime(
    name: &str,
    flag: bool,
    config: &mut Config,
    settings: impl Fn(&Config) -> &husky_config::RtProcess,
) -> Result<(), std::process::ExitCode> {
    if flag {
        config.realtime.required = true;
        let issues = config.validate();
        if !issues.is_empty() {
            for i in issues {
                crate::errln!("husky {name}: {i}");
            }
            return Err(std::process::ExitCode::from(2));
        }
    }
    if config.realtime.required
        && let Err(e) =
            husky_runtime::check_realtime_permitted(config.realtime.lock_memory, settings(config))
    {
        crate::errln!("husky {name}: {e}");
        return Err(std::process::ExitCode::FAILURE);
    }
    Ok(())
}

/// The directory of pid files and logs: `$RUNTIME_DIRECTORY` (its first entry), else
/// `$XDG_RUNTIME_DIR`, else the temporary directory (module docs).
pub fn runtime_dir() -> PathBuf {
    let first = |var: &str| {
        std::env::var_os(var)
            .and_then(|v| {
                v.to_str()
                    .and_then(|s| s.split(':').next().map(PathBuf::from))
            })
            .filter(|d| d.is_absolute() && d.is_dir())
    };
    first("RUNTIME_DIRECTORY")
        .or_else(|| first("XDG_RUNTIME_DIR"))
        .unwrap_or_else(std::env::temp_dir)
}

/// Where `husky plant-sim` under `prefix` writes its pid: [`runtime_dir`]
/// `/husky-<prefix>plant-sim.pid`.
pub fn plant_pid_file(prefix: &str) -> PathBuf {
    pid_file(prefix, "plant-sim")
}

/// The pid file of the process `name` (a subcommand: `plant-sim`, `robot-sim`, `can-driver`,
/// `mavlink-bridge`) under `prefix`: [`runtime_dir`] `/husky-<prefix><name>.pid`.
pub fn pid_file(prefix: &str, name: &str) -> PathBuf {
    runtime_dir().join(format!("husky-{prefix}{name}.pid"))
}

/// The log of the process `name` that `husky swap` started detached under `prefix`.
pub fn log_file(prefix: &str, name: &str) -> PathBuf {
    runtime_dir().join(format!("husky-{prefix}{name}.log"))
}

fn my_uid() -> u32 {
    husky_os::proc::euid()
}

/// The pid in a pid file: a regular file of at most 32 bytes, not a symlink, owned by this user
/// (or read by root). `Err` says why it was not trusted; `Ok(None)`: no such file.
pub fn read_pid_file(path: &Path) -> Result<Option<i32>, String> {
    use husky_config::fsio::{FileError, open_regular, read_bounded};
    let (file, meta) = match open_regular(path, false) {
        Ok(f) => f,
        Err(FileError::Io(e)) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("{}: {e}", path.display())),
    };
    let me = my_uid();
    if meta.uid() != me && me != 0 {
        return Err(format!(
            "{}: owned by uid {}, not by you (uid {me}): not trusted",
            path.display(),
            meta.uid()
        ));
    }
    let bytes = read_bounded(file, 32).map_err(|e| format!("{}: {e}", path.display()))?;
    let pid = std::str::from_utf8(&bytes)
        .ok()
        .and_then(|s| s.trim().parse::<i32>().ok())
        .filter(|p| *p > 0)
        .ok_or_else(|| format!("{}: not a pid", path.display()))?;
    Ok(Some(pid))
}

/// Creates `path` for writing with `O_CREAT | O_EXCL | O_NOFOLLOW`, mode 0600: never through a
/// symlink, never into a file that already exists.
pub fn create_private_file(path: &Path) -> std::io::Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .custom_flags(husky_os::fs::NOFOLLOW | husky_os::fs::CLOEXEC)
        .open(path)
}

/// True when `pid` is a live process with `name` among its arguments (`husky <name> ...`): a
/// stale pid file may name a recycled pid.
pub fn is_live(pid: i32, name: &str) -> bool {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .is_ok_and(|c| c.split(|b| *b == 0).any(|a| a == name.as_bytes()))
}

/// A pid file of this process, removed when dropped (only if it still names this process).
#[derive(Debug)]
pub struct PidFile(PathBuf);

impl PidFile {
    /// Writes this process's pid into `path` (owner-only, never through a symlink); an existing
    /// file is replaced only when it is our own and names no live `husky <name>`.
    pub fn create(path: &Path, name: &str) -> Result<Self, String> {
        let me = std::process::id();
        let write = |path: &Path| -> std::io::Result<()> {
            let mut f = create_private_file(path)?;
            f.write_all(format!("{me}\n").as_bytes())
        };
        match write(path) {
            Ok(()) => return Ok(Self(path.to_path_buf())),
            Err(e) if e.kind() != std::io::ErrorKind::AlreadyExists => {
                return Err(format!("cannot create {}: {e}", path.display()));
            }
            Err(_) => {}
        }
        // Something is there: replace it only if it is our own stale pid file.
        match read_pid_file(path) {
            Err(why) => return Err(format!("refusing the pid file {why}")),
            Ok(Some(pid)) if pid as u32 != me && is_live(pid, name) => {
                return Err(format!(
                    "{} names a live husky {name} (pid {pid})",
                    path.display()
                ));
            }
            Ok(_) => {}
        }
        match std::fs::remove_file(path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
            _ => write(path),
        }
        .map_err(|e| format!("cannot replace the stale {}: {e}", path.display()))?;
        Ok(Self(path.to_path_buf()))
    }
}

impl Drop for PidFile {
    fn drop(&mut self) {
        if read_pid_file(&self.0) == Ok(Some(std::process::id() as i32)) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

fn start(
    name: &str,
    args: &ProcessArgs,
    settings: impl Fn(&Config) -> &husky_config::RtProcess,
) -> Result<Config, std::process::ExitCode> {
    let mut config = crate::startcheck::load(&args.common.config).map_err(|e| {
        print_refusal(name, &e);
        std::process::ExitCode::from(2)
    })?;
    if let Some(p) = &args.common.prefix {
        config.ipc.prefix = p.clone();
    }
    require_realtime(name, args.realtime_required, &mut config, settings)?;
    husky_runtime::init_tracing(&config.logging).map_err(|e| {
        crate::errln!("husky {name}: {e}");
        std::process::ExitCode::from(2)
    })?;
    Ok(config)
}

/// `husky controller`: exit code 0 after a clean stop, 1 when it cannot start.
pub fn controller(args: &ProcessArgs) -> std::process::ExitCode {
    let config = match start("controller", args, |c| &c.realtime.controller) {
        Ok(c) => c,
        Err(code) => return code,
    };
    let opts = crate::node::controller::Options {
        lockstep: args.lockstep,
    };
    match crate::node::controller::run(&config, opts) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            crate::errln!("husky controller: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// `husky plant-sim`: exit code 0 after a clean stop, 1 when it cannot start (another plant).
pub fn plant_sim(args: &ProcessArgs) -> std::process::ExitCode {
    let config = match start("plant-sim", args, |c| &c.realtime.plant) {
        Ok(c) => c,
        Err(code) => return code,
    };
    let opts = crate::node::plant_sim::Options {
        lockstep: args.lockstep,
    };
    let pid_path = plant_pid_file(&config.ipc.prefix);
    let mut pid_file = None;
    let r = crate::node::plant_sim::run_with(&config, opts, || {
        // Only once the channels are ours: a refused second plant must not overwrite it.
        match PidFile::create(&pid_path, "plant-sim") {
            Ok(p) => pid_file = Some(p),
            Err(e) => tracing::warn!("no pid file (`husky swap` cannot find this plant): {e}"),
        }
    });
    drop(pid_file);
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            crate::errln!("husky plant-sim: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
