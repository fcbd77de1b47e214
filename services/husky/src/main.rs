//! `husky`: the one binary of the Husky Carbon stack.
//!
//! Every process of the stack and every operator command is a subcommand, so one build deploys
//! processes that agree on every message type and on the iceoryx2 version.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use husky_config::Config;

/// Exit code for a configuration that does not validate (or cannot be read).
const EXIT_BAD_CONFIG: u8 = 2;

#[derive(Debug, Parser)]
#[command(name = "husky", version, about = "Husky Carbon control stack", long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Validate a configuration file laid over the compiled-in defaults (no FILE: the defaults).
    ///
    /// Exit 0 with a one-line summary when valid; exit 2 with one line per problem otherwise.
    CheckConfig {
        /// TOML file, e.g. /etc/husky/husky.toml.
        file: Option<PathBuf>,
        /// Print the complete effective configuration (defaults plus the file) as TOML.
        #[arg(long)]
        print: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::CheckConfig { file, print } => check_config(file, print),
    }
}

fn check_config(file: Option<PathBuf>, print: bool) -> ExitCode {
    let origin = file
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or_else(|| "compiled-in defaults".into());
    match Config::load(file.as_deref()) {
        Ok(c) => {
            if print {
                match toml::to_string_pretty(&c) {
                    Ok(s) => print!("{s}"),
                    Err(e) => {
                        eprintln!("husky check-config: cannot print the configuration: {e}");
                        return ExitCode::FAILURE;
                    }
                }
            }
            println!("{origin}: ok: {}", c.summary());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{e}");
            ExitCode::from(EXIT_BAD_CONFIG)
        }
    }
}
