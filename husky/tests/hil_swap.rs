//! `husky swap` with the third plant (issue 17): plant-sim, the simulated robot behind the real
//! drivers (`--to robot`: robot-sim, can-driver, mavlink-bridge), and none, while one controller
//! runs. Judged on the controller's telemetry (the plant's source and epoch, the mode) and on the
//! processes (every one that a swap stops is gone). Runs alone like tests/hil.rs (its nextest
//! override): five real-time processes. ~25 s.

mod common;

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use husky_config::Config;
use ipc_types::{ControllerMode as M, Source};

const PATIENCE: Duration = Duration::from_secs(60);
const NAMES: [&str; 4] = ["plant-sim", "robot-sim", "can-driver", "mavlink-bridge"];

struct Setup {
    prefix: String,
    dir: PathBuf,
    config_path: PathBuf,
}

impl Setup {
    fn new() -> Self {
        let pid = std::process::id();
        let prefix = format!("husky_hswap{pid}_");
        let dir = std::env::temp_dir().join(format!("husky_hswap{pid}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        // 5 ports (4 CAN buses + MAVLink) in 9000..10000, below tests/hil.rs's 10000..20000.
        let base = 9000 + (pid % 200) * 5;
        let config_path = common::write_hil_config(&dir, &prefix, base);
        Self {
            prefix,
            dir,
            config_path,
        }
    }

    fn config(&self) -> Config {
        Config::load(&[&self.config_path]).expect("test config is valid")
    }

    /// `husky <args>` with this test's config and prefix; the pid files and the detached
    /// processes' logs in the test's directory.
    fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(common::EXE);
        c.args(args)
            .args(["--config", self.config_path.to_str().expect("utf-8")])
            .args(["--prefix", &self.prefix])
            .env("XDG_RUNTIME_DIR", &self.dir)
            .env_remove("RUNTIME_DIRECTORY")
            .env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC")
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null());
        c
    }

    fn run(&self, args: &[&str]) -> Output {
        self.command(args).output().expect("run husky")
    }

    /// `husky <args>`, which must succeed; its output.
    fn ok(&self, args: &[&str]) -> String {
        let o = self.run(args);
        assert!(
            o.status.success(),
            "husky {args:?}: {}\n{}",
            out(&o),
            self.logs()
        );
        out(&o)
    }

    /// `husky <args>`, which must fail with exit code 1 saying `why`.
    fn refused(&self, args: &[&str], why: &str) {
        let o = self.run(args);
        assert_eq!(o.status.code(), Some(1), "husky {args:?}: {}", out(&o));
        assert!(out(&o).contains(why), "husky {args:?}: {}", out(&o));
    }

    /// The pid in `husky-<prefix><name>.pid`, if any.
    fn pid(&self, name: &str) -> Option<i32> {
        let p = self.dir.join(format!("husky-{}{name}.pid", self.prefix));
        std::fs::read_to_string(p).ok()?.trim().parse().ok()
    }

    fn logs(&self) -> String {
        let mut out = String::new();
        for n in ["controller"].iter().chain(NAMES.iter()) {
            let p = self.dir.join(format!("husky-{}{n}.log", self.prefix));
            let p = if *n == "controller" {
                self.dir.join("controller.log")
            } else {
                p
            };
            if let Ok(t) = std::fs::read_to_string(p) {
                out.push_str(&format!("--- {n}\n{t}"));
            }
        }
        out
    }
}

impl Drop for Setup {
    fn drop(&mut self) {
        // Whatever a failed test left running under this prefix.
        for n in NAMES {
            if let Some(pid) = self.pid(n) {
                // SAFETY: kill(2) on a pid this test's swap started.
                unsafe { libc::kill(pid, libc::SIGKILL) };
            }
        }
        let _ = husky_runtime::release_prefix(&self.config());
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| s.rfind(')').map(|i| s[i + 1..].trim_start().to_string()))
        .is_some_and(|s| !s.starts_with('Z'))
}

fn out(o: &Output) -> String {
    common::text(o)
}

#[test]
fn swap_moves_a_running_controller_between_plant_sim_the_simulated_robot_and_none() {
    let s = Setup::new();
    let config = s.config();

    // The simulated robot is never put on buses that are not simulated.
    let o = Command::new(common::EXE)
        .args(["swap", "--to", "robot", "--prefix", &s.prefix])
        .env("XDG_RUNTIME_DIR", &s.dir)
        .stdin(Stdio::null())
        .output()
        .expect("run husky");
    assert_eq!(o.status.code(), Some(1), "{}", out(&o));
    assert!(out(&o).contains("udp_multicast"), "{}", out(&o));

    let mut tel = common::Telemetry::open(&config, PATIENCE);
    let log = std::fs::File::create(s.dir.join("controller.log")).expect("log");
    let mut controller = common::Proc(
        s.command(&["controller"])
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("spawn husky controller"),
    );

    s.ok(&["swap", "--to", "sim"]);
    tel.wait(
        "on plant-sim",
        || s.logs(),
        |(_, src, _)| src == Source::Sim as u32,
    );
    let sim_pid = s.pid("plant-sim").expect("plant-sim's pid file");
    let sim_epoch = tel.newest.expect("telemetry").2;

    // Into the simulated robot: plant-sim stops first, then robot-sim and the drivers.
    let o = s.ok(&["swap", "--to", "robot"]);
    assert!(o.contains("plant-sim (pid"), "{o}");
    assert!(!alive(sim_pid), "plant-sim still runs after the swap");
    let robot: Vec<i32> = NAMES[1..]
        .iter()
        .map(|n| {
            s.pid(n)
                .unwrap_or_else(|| panic!("no pid file of {n}:\n{}", s.logs()))
        })
        .collect();
    tel.wait(
        "on the drivers' epoch",
        || s.logs(),
        |(_, src, epoch)| src == Source::Hardware as u32 && epoch != sim_epoch,
    );
    // Fresh inputs through CAN and MAVLink, and no operator: it holds.
    let seen = tel.modes_for(Duration::from_secs(2));
    assert!(
        seen.iter().all(|m| *m == Some(M::Hold)),
        "moved without an operator after the swap: {seen:?}\n{}",
        s.logs()
    );
    s.ok(&["cmd", "--mode", "stand"]);
    tel.wait(
        "standing on the simulated robot",
        || s.logs(),
        |(m, src, _)| m == Some(M::Standing) && src == Source::Hardware as u32,
    );

    // A second robot is refused; the first keeps running.
    s.refused(&["swap", "--to", "robot"], "already running");
    assert!(robot.iter().all(|p| alive(*p)), "{}", s.logs());

    // Back to plant-sim: the drivers and robot-sim stop (all three gone), plant-sim starts.
    s.ok(&["swap", "--to", "sim"]);
    for (n, p) in NAMES[1..].iter().zip(&robot) {
        assert!(
            !alive(*p),
            "{n} (pid {p}) still runs after the swap to plant-sim"
        );
        assert_eq!(s.pid(n), None, "{n}'s pid file left behind");
    }
    tel.wait(
        "back on plant-sim, holding",
        || s.logs(),
        |(m, src, _)| src == Source::Sim as u32 && m == Some(M::Hold),
    );

    // No plant.
    s.ok(&["swap", "--to", "none"]);
    let sim_pid = s.pid("plant-sim");
    assert!(sim_pid.is_none_or(|p| !alive(p)), "plant-sim still runs");
    tel.wait(
        "holding without a plant",
        || s.logs(),
        |(m, _, _)| m == Some(M::Hold),
    );
    s.refused(&["swap", "--to", "none"], "no simulated plant is running");
    assert!(
        controller.terminate().success(),
        "controller:\n{}",
        s.logs()
    );
}
