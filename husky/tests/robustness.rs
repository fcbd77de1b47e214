//! Faults and bad input (issue 15 items 1-4, 11-13; issue 14 items 8-9; issue 20's
//! `check-config --print`): the built `husky` binary as a child process, one iceoryx2 prefix per
//! test (`husky_rb<pid>_<n>_`), and a runtime directory of its own for pid files.
//!
//! Every check that could hang (a FIFO, a detached child) waits at most [`PATIENCE`] and then
//! fails the test instead of hanging it.

use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

const EXE: &str = env!("CARGO_BIN_EXE_husky");
/// Generous: only to stop a hung test, never a performance bound.
const PATIENCE: Duration = Duration::from_secs(60);

fn prefix() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "husky_rb{}_{}_",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A directory of the test's own (pid files, configs, keys); removed by [`Dir::drop`].
struct Dir(PathBuf);

impl Dir {
    fn new(tag: &str) -> Self {
        let d = std::env::temp_dir().join(format!("husky_rb_{tag}_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o700)).expect("chmod");
        Self(d)
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
    fn write(&self, name: &str, text: &str) -> PathBuf {
        let p = self.path(name);
        std::fs::write(&p, text).expect("write");
        p
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn husky(args: &[&str], runtime_dir: &Path) -> Command {
    let mut c = Command::new(EXE);
    c.args(args)
        .env_remove("NOTIFY_SOCKET")
        .env_remove("RUNTIME_DIRECTORY")
        .env_remove("NO_COLOR")
        .env("XDG_RUNTIME_DIR", runtime_dir)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null());
    c
}

/// The write end of a pipe whose read end is already closed: every write gets EPIPE.
fn closed_pipe() -> Stdio {
    let mut fds = [0i32; 2];
    // SAFETY: a valid two-int buffer.
    assert_eq!(unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) }, 0);
    // SAFETY: both descriptors are fresh and ours.
    let (r, w) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
    drop(r);
    Stdio::from(w)
}

/// Waits for `child` at most [`PATIENCE`]; kills it and fails if it has not exited.
fn wait_within(child: &mut Child, what: &str) -> ExitStatus {
    let until = Instant::now() + PATIENCE;
    while Instant::now() < until {
        if let Some(s) = child.try_wait().expect("try_wait") {
            return s;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
    panic!("{what}: did not exit within {PATIENCE:?}");
}

/// Reads `r` to its end on a thread; the receiver gets the bytes at EOF.
fn drain(mut r: impl Read + Send + 'static) -> std::sync::mpsc::Receiver<Vec<u8>> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = r.read_to_end(&mut v);
        let _ = tx.send(v);
    });
    rx
}

/// The bytes at EOF, which must come within [`PATIENCE`] (a process that handed the pipe on to
/// a child that lives on never gives one).
fn eof(rx: &std::sync::mpsc::Receiver<Vec<u8>>, what: &str) -> Vec<u8> {
    rx.recv_timeout(PATIENCE)
        .unwrap_or_else(|_| panic!("{what}: the output pipe is still open after {PATIENCE:?}"))
}

/// Runs `cmd` with stdout and stderr captured; fails if it does not exit, or its output does
/// not end, within [`PATIENCE`].
fn output(mut cmd: Command, what: &str) -> Output {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn husky");
    let so = drain(child.stdout.take().expect("stdout"));
    let se = drain(child.stderr.take().expect("stderr"));
    let status = wait_within(&mut child, what);
    Output {
        status,
        stdout: eof(&so, what),
        stderr: eof(&se, what),
    }
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn check_config(file: &Path, rt: &Path) -> Output {
    output(
        husky(&["check-config", file.to_str().unwrap()], rt),
        "check-config",
    )
}

fn assert_refused(o: &Output, key: &str, needle: &str) {
    let e = text(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(2),
        "not refused: {e}{}",
        text(&o.stdout)
    );
    assert!(
        e.lines().any(|l| l.contains(key) && l.contains(needle)),
        "no line naming {key} with {needle:?}: {e}"
    );
}

fn release(prefix: &str) {
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = prefix.into();
    if let Err(left) = husky_runtime::release_prefix(&c) {
        panic!("left behind under {prefix}: {left:#?}");
    }
}

fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: a valid C string and mode.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
}

// ---- 15.1: closed pipes ----------------------------------------------------------------------

#[test]
fn husky_run_with_both_outputs_on_closed_pipes_finishes_and_exits_0() {
    let d = Dir::new("run_pipes");
    let p = prefix();
    let mut child = husky(
        &[
            "run",
            "--lockstep",
            "--duration",
            "0.3",
            "--stand",
            "0.2",
            "--no-record",
            "--prefix",
            &p,
        ],
        &d.0,
    )
    .stdout(closed_pipe())
    .stderr(closed_pipe())
    .spawn()
    .expect("spawn");
    // Was: "failed printing to stdout: Broken pipe", then an abort on the closed stderr (134).
    let s = wait_within(&mut child, "husky run");
    assert_eq!(s.code(), Some(0), "{s}");
    release(&p);
}

#[test]
fn printing_subcommands_meet_a_closed_stdout_quietly() {
    let d = Dir::new("pipes");
    let p = prefix();
    let cases: &[(&[&str], i32)] = &[
        (&["check-config"], 0),
        (&["check-config", "--print"], 0),
        (&["sim", "--columns"], 0),
        (
            &["sim", "--no-csv", "--duration", "0.1", "--stand", "0.1"],
            0,
        ),
        // Nothing runs under this prefix: exit 1 (said on stderr), but no panic on the pipe.
        (&["status", "--prefix", &p], 1),
        // Refreshes forever on a terminal; with nobody reading it stops at once.
        (&["top", "--prefix", &p], 0),
    ];
    for (args, want) in cases {
        let mut child = husky(args, &d.0)
            .stdout(closed_pipe())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn");
        let se = drain(child.stderr.take().expect("stderr"));
        let s = wait_within(&mut child, &format!("husky {args:?}"));
        let e = text(&eof(&se, "stderr"));
        assert!(!e.contains("panicked"), "husky {args:?}: {e}");
        assert_eq!(s.code(), Some(*want), "husky {args:?}: {s}: {e}");
    }
    release(&p);
}

#[test]
fn check_config_print_on_a_full_disk_is_an_error() {
    if !Path::new("/dev/full").exists() {
        eprintln!("skipped: no /dev/full");
        return;
    }
    let d = Dir::new("full");
    let full = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .expect("/dev/full");
    let mut child = husky(&["check-config", "--print"], &d.0)
        .stdout(full)
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let se = drain(child.stderr.take().expect("stderr"));
    let s = wait_within(&mut child, "check-config --print > /dev/full");
    let e = text(&eof(&se, "stderr"));
    // Was: a panic (exit 101) from print!.
    assert_eq!(s.code(), Some(1), "{e}");
    assert!(e.contains("cannot write the configuration"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
}

// ---- issue 20: check-config --print is a config file; NO_COLOR ------------------------------

#[test]
fn check_config_print_output_is_itself_a_valid_config() {
    let d = Dir::new("print");
    let overlay = d.write("over.toml", "[robot]\nmass_kg = 8.5\n");
    let o = output(
        husky(
            &["check-config", overlay.to_str().unwrap(), "--print"],
            &d.0,
        ),
        "check-config --print",
    );
    assert_eq!(o.status.code(), Some(0), "{}", text(&o.stderr));
    assert!(text(&o.stderr).contains(": ok: "), "summary not on stderr");
    let full = d.write("full.toml", &text(&o.stdout));
    let again = check_config(&full, &d.0);
    assert_eq!(
        again.status.code(),
        Some(0),
        "the printed config is refused: {}",
        text(&again.stderr)
    );
    assert!(text(&again.stdout).contains("mass 8.5 kg"));
}

#[test]
fn repeated_configs_are_laid_in_order_by_every_subcommand() {
    let d = Dir::new("layers");
    let base = d.write("base.toml", "[robot]\nmass_kg = 8.5\nthigh_m = 0.31\n");
    let over = d.write("over.toml", "[robot]\nmass_kg = 9.0\n");
    let (b, o) = (base.to_str().unwrap(), over.to_str().unwrap());
    let r = output(husky(&["check-config", b, o], &d.0), "check-config a b");
    assert_eq!(r.status.code(), Some(0), "{}", text(&r.stderr));
    let out = text(&r.stdout);
    assert!(out.contains(&format!("{b} + {o}: ok")), "{out}");
    assert!(out.contains("mass 9 kg"), "the later file wins: {out}");
    let r = output(husky(&["check-config", o, b, "--print"], &d.0), "--print");
    let printed = text(&r.stdout);
    assert!(printed.contains("mass_kg = 8.5") && printed.contains("thigh_m = 0.31"));
    // The processes take `--config` repeated: a value error names both files.
    let bad = d.write("bad.toml", "[robot]\nmass_kg = -1.0\n");
    let bad = bad.to_str().unwrap();
    let p = prefix();
    let r = output(
        husky(
            &["plant-sim", "--prefix", &p, "--config", b, "-c", bad],
            &d.0,
        ),
        "plant-sim --config a -c bad",
    );
    assert_eq!(r.status.code(), Some(2), "{}", text(&r.stderr));
    let err = text(&r.stderr);
    assert!(
        err.contains(&format!("{b} + {bad}")) && err.contains("robot.mass_kg"),
        "{err}"
    );
}

#[test]
fn no_color_turns_off_the_colour_of_log_lines_on_a_terminal() {
    if Command::new("script").arg("--version").output().is_err() {
        eprintln!("skipped: no `script` to give the child a terminal");
        return;
    }
    let d = Dir::new("color");
    let run = |no_color: bool| -> String {
        let p = prefix();
        // `husky plant-sim` logs its start at info on stderr, here a pseudo-terminal; `timeout`
        // stops it with SIGTERM after 2 s.
        let inner = format!("timeout -s TERM 2 {EXE} plant-sim --prefix {p}");
        let mut c = Command::new("script");
        c.args(["-qec", &inner, "/dev/null"])
            .env_remove("NOTIFY_SOCKET")
            .env_remove("RUNTIME_DIRECTORY")
            .env("XDG_RUNTIME_DIR", &d.0)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null());
        if no_color {
            c.env("NO_COLOR", "1");
        } else {
            c.env_remove("NO_COLOR");
        }
        let o = output(c, "script plant-sim");
        release(&p);
        text(&o.stdout)
    };
    let coloured = run(false);
    assert!(
        coloured.contains("plant-sim ready"),
        "no log line: {coloured}"
    );
    assert!(
        coloured.contains("\x1b["),
        "no colour on a terminal: {coloured:?}"
    );
    let plain = run(true);
    assert!(plain.contains("plant-sim ready"), "no log line: {plain}");
    assert!(
        !plain.contains("\x1b["),
        "colour despite NO_COLOR: {plain:?}"
    );
}

// ---- 15.3, 15.4, 15.13: files that are not what they seem; check-config's key file --------

#[test]
fn check_config_refuses_a_fifo_and_a_device_at_once() {
    let d = Dir::new("fifo");
    let fifo = d.path("husky.toml");
    mkfifo(&fifo);
    // Was: blocked in open(2) forever.
    let o = check_config(&fifo, &d.0);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
    assert!(text(&o.stderr).contains("a FIFO, not a regular file"));
    // Was: read without bound.
    let o = check_config(Path::new("/dev/zero"), &d.0);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
    assert!(text(&o.stderr).contains("a character device, not a regular file"));
    // A huge regular file is refused by its size, not read.
    let big = d.path("big.toml");
    std::fs::File::create(&big)
        .and_then(|f| f.set_len(64 << 20))
        .expect("sparse file");
    let o = check_config(&big, &d.0);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
    assert!(text(&o.stderr).contains("over the limit of 1048576 bytes"));
}

fn key_file(d: &Dir, name: &str, len: usize, mode: u32) -> PathBuf {
    let p = d.path(name);
    std::fs::write(&p, vec![7u8; len]).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
    p
}

fn with_key(d: &Dir, name: &str, key: &Path) -> PathBuf {
    d.write(
        name,
        &format!(
            "[mavlink]\nsigning_key_file = {:?}\n",
            key.to_str().unwrap()
        ),
    )
}

#[test]
fn check_config_checks_the_signing_key_file_as_the_bridge_does() {
    let d = Dir::new("key");
    let key = "mavlink.signing_key_file";
    let missing = with_key(&d, "missing.toml", &d.path("nope.key"));
    assert_refused(&check_config(&missing, &d.0), key, "No such file");
    let open = with_key(&d, "open.toml", &key_file(&d, "open.key", 32, 0o644));
    assert_refused(&check_config(&open, &d.0), key, "mode 0644");
    let long = with_key(&d, "long.toml", &key_file(&d, "long.key", 64, 0o600));
    // Was: "33 bytes".
    assert_refused(&check_config(&long, &d.0), key, "64 bytes");
    let good = with_key(&d, "good.toml", &key_file(&d, "good.key", 32, 0o600));
    let o = check_config(&good, &d.0);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o.stderr));

    // 15.4: a FIFO as the key: check-config and the bridge refuse at once (the bridge used to
    // block in open(2), deaf to SIGTERM).
    let fifo = d.path("fifo.key");
    mkfifo(&fifo);
    let cfg = with_key(&d, "fifo.toml", &fifo);
    assert_refused(&check_config(&cfg, &d.0), key, "a FIFO");
    let p = prefix();
    let o = output(
        husky(
            &[
                "mavlink-bridge",
                "--config",
                cfg.to_str().unwrap(),
                "--prefix",
                &p,
            ],
            &d.0,
        ),
        "mavlink-bridge with a FIFO key",
    );
    assert_refused(&o, key, "a FIFO");
    release(&p);
}

#[test]
fn mu_static_below_mu_coulomb_is_refused_and_long_values_are_cut() {
    let d = Dir::new("values");
    let mu = d.write("mu.toml", "[ground]\nmu_coulomb = 0.4\nmu_static = 0.3\n");
    assert_refused(
        &check_config(&mu, &d.0),
        "ground.mu_static",
        "mu_coulomb = 0.4",
    );
    let huge = "x".repeat(500_000);
    let long = d.write("long.toml", &format!("[ipc]\nprefix = \"{huge}\"\n"));
    let o = check_config(&long, &d.0);
    assert_refused(&o, "ipc.prefix", "more bytes");
    let e = text(&o.stderr);
    assert!(
        e.len() < 2000,
        "the value was echoed whole: {} bytes",
        e.len()
    );
    let bad_toml = d.write("bad.toml", &format!("[ipc]\nprefix = \"{huge}\n"));
    let e = text(&check_config(&bad_toml, &d.0).stderr);
    assert!(
        e.len() < 2000,
        "the bad line was echoed whole: {} bytes",
        e.len()
    );
}

// ---- 14.9: check-config refuses what the processes refuse -----------------------------------

#[test]
fn check_config_refuses_what_a_process_would_refuse_at_start() {
    let d = Dir::new("start");
    let cases = [
        (
            "substeps.toml",
            "[sim]\nintegrator = \"rk4\"\nsubsteps = 1\n",
            "sim.substeps",
            "RK4",
        ),
        (
            // The default stick-slip step's one sub-step of 500 us on ground of 1e8 N/m.
            "stiff.toml",
            "[ground]\nstiffness_n_m = 1.0e8\n",
            "sim.stick_slip_substeps",
            "omega_n",
        ),
        (
            "serial.toml",
            "[mavlink]\nurl = \"serial:/dev/ttyTHS1\"\n",
            "mavlink.url",
            "serial:DEVICE:BAUD",
        ),
        (
            // A JointState every 5 ms against a 5 ms staleness limit: never fresh.
            "slow.toml",
            "[controller.safety]\nstale_after_ms = 5.0\n[[can.bus]]\ninterface = \"can0\"\n\
             bitrate = 1000000\ncycle_hz = 200.0\n[[can.bus]]\ninterface = \"can1\"\n\
             bitrate = 1000000\ncycle_hz = 500.0\n[[can.bus]]\ninterface = \"can2\"\n\
             bitrate = 1000000\ncycle_hz = 500.0\n[[can.bus]]\ninterface = \"can3\"\n\
             bitrate = 1000000\ncycle_hz = 500.0\n",
            "can.bus[0].cycle_hz",
            "stale_after_ms",
        ),
        (
            // The overlay's one drive replaces all twelve of the defaults.
            "onedrive.toml",
            "[[can.drive]]\nnode_id = 1\nbus = 0\njoint = 0\n",
            "can.drive",
            "1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11 undriven",
        ),
        (
            "load.toml",
            "[[can.bus]]\ninterface = \"can0\"\nbitrate = 125000\ncycle_hz = 500.0\n\
             [[can.bus]]\ninterface = \"can1\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
             [[can.bus]]\ninterface = \"can2\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
             [[can.bus]]\ninterface = \"can3\"\nbitrate = 1000000\ncycle_hz = 500.0\n",
            "can.bus[0].cycle_hz",
            "can.load_limit_pct",
        ),
    ];
    for (name, body, key, needle) in cases {
        let f = d.write(name, body);
        assert_refused(&check_config(&f, &d.0), key, needle);
    }
    // The processes refuse them through the same check, with the same line, exit 2, before
    // touching anything (the plant used to exit 1 from inside).
    let f = d.path("substeps.toml");
    let p = prefix();
    let o = output(
        husky(
            &["plant-sim", "--config", f.to_str().unwrap(), "--prefix", &p],
            &d.0,
        ),
        "plant-sim",
    );
    assert_refused(&o, "sim.substeps", "RK4");
    release(&p);
    // A partial drive map on simulated buses (udp_multicast) is a test bench, not the robot.
    let bench = d.write(
        "bench.toml",
        "[[can.bus]]\ninterface = \"sim0\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
         transport = \"udp_multicast\"\nudp_port = 47000\n\
         [[can.drive]]\nnode_id = 1\nbus = 0\njoint = 0\n",
    );
    let o = check_config(&bench, &d.0);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o.stderr));
}

// ---- 14.8: realtime.required ----------------------------------------------------------------

fn fifo_permitted_here() -> bool {
    std::thread::spawn(|| {
        let param = libc::sched_param { sched_priority: 10 };
        // SAFETY: valid handle and parameter.
        let r =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        r == 0
    })
    .join()
    .unwrap()
}

#[test]
fn a_process_that_requires_real_time_refuses_to_start_without_it() {
    let d = Dir::new("rt");
    let p = prefix();
    let mut c = husky(&["controller", "--realtime-required", "--prefix", &p], &d.0);
    if fifo_permitted_here() {
        // SAFETY: geteuid(2) cannot fail.
        if unsafe { libc::geteuid() } == 0 {
            eprintln!("skipped: this machine grants SCHED_FIFO to root, nothing to refuse");
            return;
        }
        use std::os::unix::process::CommandExt;
        // SAFETY: setrlimit(2) is async-signal-safe; a non-root child without CAP_SYS_NICE
        // then cannot have SCHED_FIFO.
        unsafe {
            c.pre_exec(|| {
                let zero = libc::rlimit {
                    rlim_cur: 0,
                    rlim_max: 0,
                };
                if libc::setrlimit(libc::RLIMIT_RTPRIO, &zero) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    let o = output(c, "controller --realtime-required");
    let e = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert_eq!(e.lines().count(), 1, "not one line: {e}");
    for needle in [
        "realtime.required",
        "SCHED_FIFO priority 80",
        "LimitRTPRIO",
        "CAP_SYS_NICE",
    ] {
        assert!(e.contains(needle), "{needle:?} missing: {e}");
    }
    // The key in a file does the same; with no priority to ask for it is a config error.
    let f = d.write("rt.toml", "[realtime]\nrequired = true\n");
    let o = output(
        husky(
            &["plant-sim", "--config", f.to_str().unwrap(), "--prefix", &p],
            &d.0,
        ),
        "plant-sim realtime.required",
    );
    assert_eq!(o.status.code(), Some(1), "{}", text(&o.stderr));
    assert!(text(&o.stderr).contains("SCHED_FIFO priority 79"));
    let f = d.write(
        "rt0.toml",
        "[realtime]\nrequired = true\ncontroller = { priority = 0, cpus = [] }\n",
    );
    assert_refused(
        &check_config(&f, &d.0),
        "realtime.controller.priority",
        "realtime.required",
    );
    release(&p);
}

// ---- 15.11: the pid file; 15.2: swap detaches ----------------------------------------------

fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
    let until = Instant::now() + PATIENCE;
    while Instant::now() < until {
        if f() {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("{what}: not within {PATIENCE:?}");
}

#[test]
fn the_plant_never_writes_its_pid_file_through_a_symlink() {
    let d = Dir::new("pidlink");
    let p = prefix();
    let victim = d.write("victim", "precious\n");
    let pid_path = d.path(&format!("husky-{p}plant-sim.pid"));
    std::os::unix::fs::symlink(&victim, &pid_path).unwrap();
    let mut plant = husky(&["plant-sim", "--prefix", &p], &d.0)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let se = drain(plant.stderr.take().unwrap());
    // The plant runs (it only loses `husky swap`'s way to find it) and says why.
    let node_up = || {
        let mut c = husky_config::Config::defaults();
        c.ipc.prefix = p.clone();
        !husky_runtime::prefix_leftovers(&c).other.is_empty()
    };
    wait_for("plant start", node_up);
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: kill(2) on our own, unreaped child.
    unsafe { libc::kill(plant.id() as i32, libc::SIGTERM) };
    let s = wait_within(&mut plant, "plant-sim");
    let e = text(&eof(&se, "plant-sim"));
    assert!(s.success(), "{s}: {e}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious\n");
    assert!(
        std::fs::symlink_metadata(&pid_path)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    assert!(
        e.contains("no pid file") && e.contains("symbolic link"),
        "{e}"
    );
    release(&p);
}

#[test]
fn swap_to_sim_detaches_the_plant_and_writes_an_owner_only_pid_file() {
    let d = Dir::new("swap");
    let p = prefix();
    let pid_path = d.path(&format!("husky-{p}plant-sim.pid"));
    // A stale pid file of our own (a SIGKILLed plant) is replaced.
    std::fs::write(&pid_path, "999999999\n").unwrap();
    // `x=$(husky swap --to sim 2>&1)`: the capture ends when every writer has closed the pipe.
    // It never did: the detached plant kept the caller's stderr.
    let o = output(
        husky(&["swap", "--to", "sim", "--prefix", &p], &d.0),
        "swap --to sim",
    );
    assert_eq!(o.status.code(), Some(0), "{}", text(&o.stderr));
    assert!(text(&o.stdout).contains("plant-sim started"));
    let pid: i32 = std::fs::read_to_string(&pid_path)
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    let meta = std::fs::symlink_metadata(&pid_path).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o600);
    // Its own session: a signal to the caller's process group (a `timeout`) does not reach it.
    // SAFETY: getsid(2) on a pid and on ourselves.
    let (theirs, ours) = unsafe { (libc::getsid(pid), libc::getsid(0)) };
    assert_eq!(theirs, pid, "not a session leader");
    assert_ne!(theirs, ours);
    let o = output(
        husky(&["swap", "--to", "none", "--prefix", &p], &d.0),
        "swap --to none",
    );
    assert_eq!(o.status.code(), Some(0), "{}", text(&o.stderr));
    assert!(!pid_path.exists(), "the pid file outlived the plant");
    wait_for("plant gone", || {
        let mut c = husky_config::Config::defaults();
        c.ipc.prefix = p.clone();
        husky_runtime::prefix_leftovers(&c).other.is_empty()
    });
    release(&p);
}

#[test]
fn a_pid_file_of_another_kind_is_not_trusted() {
    let d = Dir::new("pidfifo");
    let p = prefix();
    let pid_path = d.path(&format!("husky-{p}plant-sim.pid"));
    mkfifo(&pid_path);
    // Was: read_to_string on the FIFO, blocked forever.
    let o = output(
        husky(&["swap", "--to", "none", "--prefix", &p], &d.0),
        "swap on a FIFO",
    );
    assert_eq!(o.status.code(), Some(1), "{}", text(&o.stderr));
    let e = text(&o.stderr);
    assert!(
        e.contains("a FIFO") && e.contains("no simulated plant"),
        "{e}"
    );
}

// ---- 15.12: the iceoryx2 management segment -------------------------------------------------

#[test]
fn no_file_of_a_prefix_is_writable_by_others() {
    let d = Dir::new("shm");
    let p = prefix();
    let mut c = husky_config::Config::defaults();
    c.ipc.prefix = p.clone();
    // `husky status` creates a node (and with it the prefix's management segment) and exits;
    // the segment stays.
    let o = output(husky(&["status", "--prefix", &p], &d.0), "status");
    // Nothing runs under the prefix: exit 1, saying so.
    assert_eq!(o.status.code(), Some(1), "{}", text(&o.stderr));
    assert!(
        text(&o.stderr).contains("no node is running"),
        "{}",
        text(&o.stderr)
    );
    // Judged before this test creates a node of its own (which would fix the mode itself).
    let left = husky_runtime::prefix_leftovers(&c);
    assert!(!left.management_segment.is_empty(), "no management segment");
    for f in left.management_segment.iter().chain(&left.other) {
        let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode & 0o022, 0, "{} is {mode:04o}", f.display());
    }
    for f in &left.management_segment {
        let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
        // Was 0666 (iceoryx2 creates it with global access).
        assert_eq!(mode, 0o600, "{}", f.display());
    }
    // Later nodes of the same prefix still open it.
    let node = husky_runtime::create_node(&c, "probe").expect("node");
    let second = husky_runtime::create_node(&c, "probe2").expect("second node");
    drop((second, node));
    release(&p);
}
