//! The mode machine, transition by transition: every (state, event) cell of the table in
//! docs/state-machine.md against `modes::transition`, and every mode's commands against
//! `modes::commands`. The table is the specification; a cell that disagrees with the code, a
//! state or event the table lacks, or a reachable state it does not list fails the test.

use std::collections::{BTreeSet, HashMap};

use husky_controller::modes::{Action, Event, State, Thrust, commands, transition};
use ipc_types::{ControllerMode, JointMode};

fn doc() -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/state-machine.md");
    std::fs::read_to_string(path).expect("docs/state-machine.md")
}

/// The rows of the markdown table whose header's first cell is `first`.
fn table(doc: &str, first: &str) -> (Vec<String>, Vec<Vec<String>>) {
    let mut lines = doc
        .lines()
        .skip_while(|l| !l.starts_with('|') || l.split('|').nth(1).map(str::trim) != Some(first));
    let cells = |l: &str| -> Vec<String> {
        l.trim()
            .trim_matches('|')
            .split('|')
            .map(|c| c.trim().to_string())
            .collect()
    };
    let header = cells(lines.next().unwrap_or_else(|| panic!("no table {first}")));
    let rows = lines
        .skip(1)
        .take_while(|l| l.starts_with('|'))
        .map(cells)
        .collect();
    (header, rows)
}

fn mode(name: &str) -> ControllerMode {
    ControllerMode::ALL
        .into_iter()
        .find(|m| m.name() == name)
        .unwrap_or_else(|| panic!("unknown mode {name}"))
}

fn state(name: &str) -> State {
    let (m, pending) = name.split_once('+').unwrap_or((name, ""));
    State {
        mode: mode(m),
        stand_pending: pending == "stand",
        walk_pending: pending == "walk",
    }
}

fn name(s: State) -> String {
    let p = match (s.stand_pending, s.walk_pending) {
        (true, false) => "+stand",
        (false, true) => "+walk",
        (false, false) => "",
        (true, true) => "+stand+walk",
    };
    format!("{}{p}", s.mode.name())
}

fn event(name: &str) -> Event {
    Event::ALL
        .into_iter()
        .find(|e| format!("{e:?}") == name)
        .unwrap_or_else(|| panic!("unknown event {name}"))
}

fn action(name: &str) -> Action {
    match name {
        "" => Action::None,
        "enter standing" => Action::EnterStanding,
        "start gait" => Action::StartGait,
        "end gait" => Action::EndGait,
        other => panic!("unknown action {other:?}"),
    }
}

#[test]
fn every_transition_is_the_documented_one() {
    let doc = doc();
    let (header, rows) = table(&doc, "state");
    let events: Vec<Event> = header[1..].iter().map(|e| event(e)).collect();
    assert_eq!(
        events
            .iter()
            .copied()
            .collect::<std::collections::HashSet<_>>()
            .len(),
        Event::ALL.len(),
        "the table has a column for every event: {header:?}"
    );
    let mut listed = HashMap::new();
    for row in &rows {
        let from = state(&row[0]);
        assert_eq!(row.len(), header.len(), "row {}", row[0]);
        for (cell, &e) in row[1..].iter().zip(&events) {
            let (want, want_action) = if cell == "·" {
                (from, Action::None)
            } else {
                let (s, a) = cell.split_once(" (").unwrap_or((cell.as_str(), ")"));
                (state(s), action(a.trim_end_matches(')')))
            };
            let got = transition(from, e);
            assert_eq!(
                got,
                (want, want_action),
                "{} on {e:?}: the table says {cell:?}, the code gives {} {:?}",
                row[0],
                name(got.0),
                got.1
            );
        }
        assert!(
            listed.insert(name(from), from).is_none(),
            "{} twice",
            row[0]
        );
    }
    // Every state reachable from the start by any events is a row of the table (so the table
    // covers every (state, event) pair the controller can meet).
    let mut seen = BTreeSet::new();
    let mut todo = vec![State::START];
    while let Some(s) = todo.pop() {
        if !seen.insert(name(s)) {
            continue;
        }
        assert!(
            listed.contains_key(&name(s)),
            "{} is reachable but not in the table",
            name(s)
        );
        for e in Event::ALL {
            todo.push(transition(s, e).0);
        }
    }
    assert_eq!(
        seen.len(),
        listed.len(),
        "rows that are never reached: {:?}",
        listed
            .keys()
            .filter(|k| !seen.contains(*k))
            .collect::<Vec<_>>()
    );
    // Every mode appears.
    let modes: BTreeSet<_> = listed.values().map(|s| s.mode as u32).collect();
    assert_eq!(modes.len(), ControllerMode::ALL.len());
}

#[test]
fn every_mode_commands_what_the_table_says() {
    let doc = doc();
    let (header, rows) = table(&doc, "mode");
    assert_eq!(header, ["mode", "joints", "thrust", "armed"]);
    assert_eq!(rows.len(), ControllerMode::ALL.len());
    for row in rows {
        let m = mode(&row[0]);
        let c = commands(m);
        let joints = match row[1].as_str() {
            "Hold" => JointMode::Hold,
            "Track" => JointMode::Track,
            "EStop" => JointMode::EStop,
            other => panic!("{other}"),
        };
        let thrust = match row[2].as_str() {
            "zero" => Thrust::Zero,
            "attitude" => Thrust::Attitude,
            other => panic!("{other}"),
        };
        assert_eq!(c.joints, joints, "{}", row[0]);
        assert_eq!(c.thrust, thrust, "{}", row[0]);
        assert_eq!(c.armed, row[3] == "1", "{}", row[0]);
        // The passive modes are exactly those that move nothing.
        assert_eq!(
            m.is_passive(),
            c.joints != JointMode::Track && c.thrust == Thrust::Zero && !c.armed,
            "{}",
            row[0]
        );
    }
}

#[test]
fn nothing_leaves_a_passive_mode_without_a_stand_or_the_clear() {
    // From every passive state, any sequence of events without Stand (and, from EStop, Clear)
    // stays passive: checked over every state reachable that way.
    let mut seen = BTreeSet::new();
    let starts = [State::START, state("Hold"), state("EStop")];
    let mut todo: Vec<State> = starts.to_vec();
    while let Some(s) = todo.pop() {
        if !seen.insert(name(s)) {
            continue;
        }
        assert!(s.mode.is_passive(), "{} reached without a Stand", name(s));
        for e in Event::ALL {
            if e == Event::Stand {
                continue;
            }
            let (n, a) = transition(s, e);
            assert_ne!(a, Action::EnterStanding, "{} on {e:?}", name(s));
            todo.push(n);
        }
    }
    // And a Stand given before the latest entry into passive does not survive it.
    for entry in [Event::Fault, Event::NewPlant, Event::EStop] {
        let s = transition(state("Standing"), entry).0;
        assert!(!s.stand_pending, "{entry:?}");
        let s = transition(transition(state("Idle"), Event::Stand).0, entry).0;
        if entry != Event::Fault {
            assert!(!s.stand_pending, "pending Stand survived {entry:?}");
        }
    }
}
