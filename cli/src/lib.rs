//! What every pedreg binary shares on its command line: the logging flags and their set-up, the
//! two bearer tokens of a server, and how a failure is reported.
//!
//! ```
//! use clap::Parser;
//! #[derive(Parser)]
//! struct Cli {
//!     #[command(flatten)]
//!     log: pedreg_cli::LogArgs,
//! }
//! let cli = Cli::parse_from(["demo", "--quiet"]);
//! assert_eq!(cli.log.default_level(), "warn");
//! ```

use std::io::IsTerminal;
use std::process::ExitCode;

/// The tracing targets of pedreg's crates and binaries.
const OWN_TARGETS: [&str; 12] = [
    "pedreg_proto",
    "pedreg_sim",
    "pedreg_qnet",
    "pedreg_replay",
    "pedreg_learner",
    "pedreg_actor",
    "pedreg_deploy",
    "learner",
    "actor",
    "replay",
    "deploy",
    "sim",
];

/// `--quiet` and `--verbose`; `RUST_LOG`, when set, wins over both.
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct LogArgs {
    /// Only warnings and errors.
    #[arg(long, short, global = true, conflicts_with = "verbose")]
    pub quiet: bool,
    /// More detail: -v per-episode and per-connection events, -vv everything.
    #[arg(long, short, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
}

impl LogArgs {
    /// The same flags for a child process (a supervisor's workers).
    pub fn to_args(&self) -> Vec<String> {
        let mut args = Vec::new();
        if self.quiet {
            args.push("--quiet".into());
        }
        if self.verbose > 0 {
            args.push(format!("-{}", "v".repeat(usize::from(self.verbose))));
        }
        args
    }

    /// The level for pedreg's own events when `RUST_LOG` is not set.
    pub fn default_level(&self) -> &'static str {
        match (self.quiet, self.verbose) {
            (true, _) => "warn",
            (false, 0) => "info",
            (false, 1) => "debug",
            (false, _) => "trace",
        }
    }

    /// Logs to stderr, in colour only when stderr is a terminal. Other crates' events stay at
    /// warn unless `-vv` or `RUST_LOG` asks for them.
    pub fn init(&self) {
        self.init_with(None);
    }

    /// A live view for a long-running command: `Some` lines redrawn in place when stderr is a
    /// terminal (and not `--quiet`), `None` elsewhere. Pass it to [`LogArgs::init_with`] so
    /// that log lines print above it instead of through it.
    pub fn terminal(&self) -> Option<indicatif::MultiProgress> {
        (!self.quiet && std::io::stderr().is_terminal()).then(indicatif::MultiProgress::new)
    }

    /// [`LogArgs::init`], with every log line written above the live view's lines when given.
    pub fn init_with(&self, live: Option<&indicatif::MultiProgress>) {
        let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
            let own = self.default_level();
            let others = if self.verbose >= 2 { own } else { "warn" };
            let mut directives = others.to_string();
            for target in OWN_TARGETS {
                directives.push_str(&format!(",{target}={own}"));
            }
            tracing_subscriber::EnvFilter::new(directives)
        });
        let builder = tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_ansi(std::io::stderr().is_terminal());
        match live.cloned() {
            Some(live) => builder.with_writer(move || AboveLive(live.clone())).init(),
            None => builder.with_writer(std::io::stderr).init(),
        }
    }
}

/// Writes to stderr with the live view's lines cleared and redrawn around it.
struct AboveLive(indicatif::MultiProgress);

impl std::io::Write for AboveLive {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.suspend(|| std::io::stderr().write(buf))
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// The two bearer tokens a server checks.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TokenArgs {
    /// The token that may read and write (actors, the learner).
    #[arg(long, env = "PEDREG_ACTOR_TOKEN", hide_env_values = true)]
    pub actor_token: Option<String>,
    /// The token that may only read (robots).
    #[arg(long, env = "PEDREG_ROBOT_TOKEN", hide_env_values = true)]
    pub robot_token: Option<String>,
}

/// An error and its causes in one line, each text once: libraries often repeat the message of the
/// error they wrap ("binding …: Address already in use: Address already in use").
pub fn one_line(error: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in error.chain() {
        let text = cause.to_string();
        if text.is_empty() || out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// Runs a binary's body and reports a failure as one line on stderr (no backtrace: the line says
/// what was wrong and, where the code knows, what to do), with exit status 1.
pub fn run(name: &str, body: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    match body() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;

    #[test]
    fn one_line_says_each_cause_once() {
        let io = std::io::Error::new(std::io::ErrorKind::AddrInUse, "Address already in use");
        let e = Err::<(), _>(io)
            .context("binding the Prometheus endpoint 127.0.0.1:9464: Address already in use")
            .context("starting the learner")
            .unwrap_err();
        assert_eq!(
            one_line(&e),
            "starting the learner: binding the Prometheus endpoint 127.0.0.1:9464: Address already in use"
        );
    }

    #[test]
    fn the_flags_set_the_default_level() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            log: LogArgs,
        }
        let level = |args: &[&str]| Cli::parse_from(args).log.default_level();
        assert_eq!(level(&["x"]), "info");
        assert_eq!(level(&["x", "-q"]), "warn");
        assert_eq!(level(&["x", "-v"]), "debug");
        assert_eq!(level(&["x", "-vv"]), "trace");
        assert!(Cli::try_parse_from(["x", "-q", "-v"]).is_err());
        // A child gets the same flags back.
        for flags in [&["x"][..], &["x", "-q"], &["x", "-vv"]] {
            let log = Cli::parse_from(flags).log;
            let mut again = vec!["x".to_string()];
            again.extend(log.to_args());
            assert_eq!(
                Cli::parse_from(again).log.default_level(),
                log.default_level()
            );
        }
    }
}
