//! `husky plot`: figures from a recording of a real (in-process, lockstep) run.
//!
//! The recording is written here by a minimal test-support writer that follows the recorder's
//! contract (one channel per service, topic = service name, encoding `json`, data = the serde
//! JSON of the message, log time = header stamp); the production writer is `husky record`'s.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use husky::plot::{PlotOptions, plot_run};
use husky::scenario::{self, Profile, Scenario};
use husky_config::Config;
use ipc_types::{
    BodyState, ControllerTelemetry, GrfEstimate, JointCommand, JointState, Message, SimTruth,
    ThrustCommand,
};

mod common;
use common::FIGURES;

/// Test support: the recorder's contract, nothing more.
struct Recording {
    w: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    channels: BTreeMap<&'static str, u16>,
    seq: u32,
}

impl Recording {
    fn create(path: &Path) -> Recording {
        let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        Recording {
            w: mcap::Writer::new(f).unwrap(),
            channels: BTreeMap::new(),
            seq: 0,
        }
    }
    fn write<T: Message>(&mut self, msg: &T) {
        let id = match self.channels.get(T::SERVICE) {
            Some(id) => *id,
            None => {
                let id = self
                    .w
                    .add_channel(0, T::SERVICE, "json", &BTreeMap::new())
                    .unwrap();
                self.channels.insert(T::SERVICE, id);
                id
            }
        };
        self.seq += 1;
        let stamp = msg.header().stamp_ns;
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: self.seq,
            log_time: stamp,
            publish_time: stamp,
        };
        self.w
            .write_to_known_channel(&header, &serde_json::to_vec(msg).unwrap())
            .unwrap();
    }
    fn finish(mut self) {
        self.w.finish().unwrap();
    }
}

/// Stand 1 s, walk 2 s at the paper's 0.2 m/s, every channel recorded (SimTruth optional), plus
/// a summary.json whose `config` is the run's configuration.
fn record_run(dir: &Path, with_truth: bool) {
    std::fs::create_dir_all(dir).unwrap();
    let config = Config::defaults();
    let sc = Scenario {
        stand_s: 1.0,
        walk_s: 2.0,
        velocity: [0.2, 0.0],
        profile: Profile::Step,
    };
    let mut rec = Recording::create(&dir.join("recording.mcap"));
    let summary = scenario::run_with_plant_samples(&config, &sc, |row, js, bs| {
        rec.write::<JointState>(js);
        rec.write::<BodyState>(bs);
        if with_truth {
            rec.write::<SimTruth>(&row.truth);
        }
        rec.write::<JointCommand>(&row.out.joints);
        rec.write::<ThrustCommand>(&row.out.thrust);
        rec.write::<GrfEstimate>(&row.out.grf);
        rec.write::<ControllerTelemetry>(&row.out.telemetry);
    })
    .unwrap();
    rec.finish();
    let json = serde_json::json!({ "summary": summary, "config": config });
    std::fs::write(dir.join("summary.json"), json.to_string()).unwrap();
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("husky-plot-{}-{name}", std::process::id()))
}

/// A recorded run with truth in its own directory (tests run as separate processes).
fn sim_run(name: &str) -> PathBuf {
    let d = tmp(name);
    record_run(&d, true);
    d
}

/// Width, height, pixel variance (grey level) and the number of distinct colours.
fn image_stats(path: &Path) -> (u32, u32, f64, usize) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let bytes = &buf[..info.buffer_size()];
    let channels = info.color_type.samples();
    assert!(channels >= 3, "{}: not an RGB image", path.display());
    let mut colours = std::collections::HashSet::new();
    let (mut sum, mut sum2, mut n) = (0.0, 0.0, 0.0);
    for px in bytes.chunks_exact(channels) {
        colours.insert((px[0], px[1], px[2]));
        let g = (f64::from(px[0]) + f64::from(px[1]) + f64::from(px[2])) / 3.0;
        sum += g;
        sum2 += g * g;
        n += 1.0;
    }
    let mean = sum / n;
    (
        info.width,
        info.height,
        sum2 / n - mean * mean,
        colours.len(),
    )
}

fn assert_figures(out: &Path, written: &[PathBuf]) {
    for name in FIGURES {
        let p = out.join(name);
        assert!(written.contains(&p), "{name} not reported: {written:?}");
        let (w, h, var, colours) = image_stats(&p);
        assert_eq!((w, h), (1600, 1000), "{name}");
        // A white page with a few lines has a variance near 0 and a handful of colours;
        // a figure with text (anti-aliased) and several coloured lines has far more.
        assert!(var > 100.0, "{name}: pixel variance {var:.1}: blank?");
        assert!(colours > 50, "{name}: only {colours} colours: blank?");
    }
}

#[test]
fn every_figure_of_a_simulated_run_is_drawn() {
    let dir = sim_run("sim");
    let out = dir.join("figures");
    let report = plot_run(&dir, &out, &PlotOptions::default()).unwrap();
    assert!(report.skipped.is_empty(), "{:?}", report.skipped);
    assert_figures(&out, &report.figures);
    assert!(
        report.notes.is_empty(),
        "config should come from summary.json: {:?}",
        report.notes
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_run_without_truth_still_plots_and_says_so() {
    let dir = tmp("hw");
    record_run(&dir, false);
    std::fs::remove_file(dir.join("summary.json")).unwrap();
    let out = dir.join("plots");
    let report = plot_run(&dir, &out, &PlotOptions { mu: Some(0.3) }).unwrap();
    assert!(report.skipped.is_empty(), "{:?}", report.skipped);
    assert_figures(&out, &report.figures);
    let notes = report.notes.join("\n");
    assert!(notes.contains(SimTruth::SERVICE), "{notes}");
    assert!(notes.contains("summary.json"), "{notes}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn missing_inputs_are_clear_errors() {
    let e = plot_run(&tmp("absent"), &tmp("absent-out"), &PlotOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("does not exist"), "{e}");
    let empty = tmp("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = plot_run(&empty, &empty.join("plots"), &PlotOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("recording.mcap not found"), "{e}");
    std::fs::write(empty.join("recording.mcap"), b"garbage").unwrap();
    let e = plot_run(&empty, &empty.join("plots"), &PlotOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a readable MCAP"), "{e}");
    std::fs::remove_dir_all(&empty).unwrap();
}

#[test]
fn a_recording_without_a_channel_skips_its_figures_with_the_reason() {
    let dir = tmp("partial");
    std::fs::create_dir_all(&dir).unwrap();
    // Only GrfEstimate: the force and cone figures draw, the others name what is missing.
    let mut rec = Recording::create(&dir.join("recording.mcap"));
    let config = Config::defaults();
    let sc = Scenario {
        stand_s: 1.0,
        walk_s: 0.5,
        ..Scenario::default()
    };
    scenario::run(&config, &sc, |row| rec.write::<GrfEstimate>(&row.out.grf)).unwrap();
    rec.finish();
    let report = plot_run(&dir, &dir.join("plots"), &PlotOptions::default()).unwrap();
    let drawn: Vec<_> = report
        .figures
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(drawn, ["fig7_cone.png", "fig9_grf.png"]);
    let skipped: BTreeMap<_, _> = report.skipped.iter().cloned().collect();
    assert!(skipped["fig8_legs.png"].contains(JointState::SERVICE));
    assert!(skipped["fig10_erg.png"].contains(ControllerTelemetry::SERVICE));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn husky_plot_on_the_command_line() {
    let dir = sim_run("cli");
    let out = dir.join("figures");
    let o = Command::new(env!("CARGO_BIN_EXE_husky"))
        .arg("plot")
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    for name in FIGURES {
        assert!(out.join(name).is_file(), "{name}");
        assert!(stdout.contains(name), "{stdout}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
    let bad = tmp("no-such-run");
    let o = Command::new(env!("CARGO_BIN_EXE_husky"))
        .arg("plot")
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("husky plot:") && stderr.contains("does not exist"),
        "{stderr}"
    );
}
