//! `--csv`: one CSV file per channel, flattened column names.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use anyhow::Context;
use serde_json::Value;

use super::{AnyMsg, ChannelSpec};

/// The flattened column names of `v` (`header.seq`, `position.0`, `foot_force.3.2`).
pub fn column_names(v: &Value) -> Vec<String> {
    fn walk(v: &Value, prefix: &str, out: &mut Vec<String>) {
        let join = |k: &str| {
            if prefix.is_empty() {
                k.to_string()
            } else {
                format!("{prefix}.{k}")
            }
        };
        match v {
            Value::Object(m) => m.iter().for_each(|(k, v)| walk(v, &join(k), out)),
            Value::Array(a) => a
                .iter()
                .enumerate()
                .for_each(|(i, v)| walk(v, &join(&i.to_string()), out)),
            _ => out.push(prefix.to_string()),
        }
    }
    let mut out = Vec::new();
    walk(v, "", &mut out);
    out
}

/// Appends the values of `v` as one CSV row (no newline), in [`column_names`] order. Numbers in
/// serde_json's shortest round-trip form; a non-finite float (JSON null) is an empty cell.
pub fn write_csv_values(v: &Value, row: &mut String) {
    fn walk(v: &Value, row: &mut String, first: &mut bool) {
        match v {
            Value::Object(m) => m.values().for_each(|v| walk(v, row, first)),
            Value::Array(a) => a.iter().for_each(|v| walk(v, row, first)),
            leaf => {
                if !*first {
                    row.push(',');
                }
                *first = false;
                match leaf {
                    Value::Number(n) => row.push_str(&n.to_string()),
                    Value::Bool(b) => row.push_str(if *b { "true" } else { "false" }),
                    Value::String(s) => {
                        if s.contains([',', '"', '\n', '\r']) {
                            row.push('"');
                            row.push_str(&s.replace('"', "\"\""));
                            row.push('"');
                        } else {
                            row.push_str(s);
                        }
                    }
                    _ => {}
                }
            }
        }
    }
    let mut first = true;
    walk(v, row, &mut first);
}

/// The CSV side of the writer: one file per channel, created with the channel's first sample.
pub(crate) struct CsvSet {
    dir: PathBuf,
    files: Vec<Option<BufWriter<File>>>,
    names: Vec<String>,
    row: String,
}

impl CsvSet {
    pub fn new(dir: PathBuf, specs: &[ChannelSpec]) -> Self {
        Self {
            dir,
            files: specs.iter().map(|_| None).collect(),
            names: specs.iter().map(|s| s.csv_name.clone()).collect(),
            row: String::with_capacity(8192),
        }
    }
    pub fn write(&mut self, channel: usize, msg: &AnyMsg) -> anyhow::Result<()> {
        let v = msg.to_value()?;
        if self.files[channel].is_none() {
            let path = self.dir.join(format!("{}.csv", self.names[channel]));
            let f =
                File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
            let mut w = BufWriter::new(f);
            writeln!(w, "{}", column_names(&v).join(","))?;
            self.files[channel] = Some(w);
        }
        if let Some(w) = self.files[channel].as_mut() {
            self.row.clear();
            write_csv_values(&v, &mut self.row);
            self.row.push('\n');
            w.write_all(self.row.as_bytes())?;
        }
        Ok(())
    }
    pub fn finish(&mut self) -> anyhow::Result<()> {
        for w in self.files.iter_mut().flatten() {
            w.flush()?;
        }
        Ok(())
    }
}
