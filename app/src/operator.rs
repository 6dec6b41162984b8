//! What an operator can ask of a run besides the window: e-stop, hold and
//! teleop, from a signal (SIGUSR1 = e-stop), a file (`<run dir>/estop`
//! present = e-stop) or a control script (`--control FILE`, or `-` for
//! stdin), so that headless runs and CI drive the same paths as the window.
//!
//! Recording commands go the same way: `next`, `rerecord`, `discard`,
//! `stop-recording`.
//!
//! A control script has one command per line, optionally at a time in
//! seconds since the start: `2.5 estop`, `4 teleop`, `hold`. `#` starts a
//! comment.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver};

use anyhow::{bail, Context};

use crate::signals;

pub use foresight_runtime::operator::Command;

/// A command and where it came from (for the event log).
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    pub command: Command,
    pub source: String,
}

/// One script line: `[SECONDS] COMMAND` or `[SECONDS] task TEXT…`; `None`
/// for blanks and comments.
pub fn parse_line(line: &str) -> Result<Option<(Option<f64>, Command)>, String> {
    let line = line.split('#').next().unwrap_or("").trim();
    let mut words: Vec<&str> = line.split_whitespace().collect();
    let at_task = |w: &[&str]| w.first() == Some(&"task") || (w.len() > 1 && w[1] == "task");
    if at_task(&words) {
        let skip = if words[0] == "task" { 1 } else { 2 };
        let text = words[skip..].join(" ");
        if text.is_empty() {
            return Err("`task` needs the task's text".into());
        }
        words.truncate(skip);
        let at = match words.as_slice() {
            [t, _] => Some(t.parse::<f64>().map_err(|_| format!("`{t}` is not a time in seconds"))?),
            _ => None,
        };
        return Ok(Some((at, Command::Task(text))));
    }
    let (at, word) = match words.as_slice() {
        [] => return Ok(None),
        [cmd] => (None, *cmd),
        [t, cmd] => {
            let t: f64 = t.parse().map_err(|_| format!("`{t}` is not a time in seconds"))?;
            if !(t >= 0.0 && t.is_finite()) {
                return Err(format!("time {t} must be a non-negative number of seconds"));
            }
            (Some(t), *cmd)
        }
        _ => return Err(format!("`{line}`: expected `[SECONDS] COMMAND`")),
    };
    let command = Command::parse(word).ok_or_else(|| {
        format!("unknown command `{word}` (known: estop, hold, teleop, policy, next, rerecord, discard, stop-recording, task)")
    })?;
    Ok(Some((at, command)))
}

/// A control script read in full before the run starts: a mistake in it is
/// a bad-input error, not a surprise halfway through.
pub fn read_script(path: &Path) -> anyhow::Result<Vec<(f64, Command)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        match parse_line(line) {
            Ok(Some((at, c))) => out.push((at.unwrap_or(0.0), c)),
            Ok(None) => {}
            Err(e) => bail!("{}:{}: {e}", path.display(), i + 1),
        }
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

/// Where a run's control commands come from.
pub enum Control {
    None,
    Script(Vec<(f64, Command)>),
    Stdin,
}

impl Control {
    pub fn from_arg(arg: Option<&Path>) -> anyhow::Result<Control> {
        Ok(match arg {
            None => Control::None,
            Some(p) if p == Path::new("-") => Control::Stdin,
            Some(p) => Control::Script(read_script(p)?),
        })
    }
}

pub struct OperatorInputs {
    estop_file: PathBuf,
    file_latched: bool,
    script: Vec<(f64, Command)>,
    stdin: Option<Receiver<Command>>,
    window: Option<Receiver<Command>>,
    start_ns: u64,
}

impl OperatorInputs {
    pub fn new(run_dir: &Path, control: Control, start_ns: u64) -> Self {
        let (script, stdin) = match control {
            Control::None => (Vec::new(), None),
            Control::Script(s) => (s, None),
            Control::Stdin => (Vec::new(), Some(spawn_stdin_reader())),
        };
        Self { estop_file: run_dir.join("estop"), file_latched: false, script, stdin, window: None, start_ns }
    }

    /// Also take the window's commands.
    pub fn with_window(mut self, window: Option<Receiver<Command>>) -> Self {
        self.window = window;
        self
    }

    pub fn estop_file(&self) -> &Path {
        &self.estop_file
    }

    /// The e-stop file is there: nothing may resume until it is removed.
    pub fn estop_file_present(&self) -> bool {
        self.estop_file.exists()
    }

    /// What was asked since the last poll.
    pub fn poll(&mut self, now_ns: u64) -> Vec<Request> {
        let mut out = Vec::new();
        if signals::take_estop() {
            out.push(Request { command: Command::EStop, source: "SIGUSR1".into() });
        }
        let present = self.estop_file_present();
        if present && !self.file_latched {
            out.push(Request { command: Command::EStop, source: format!("file {}", self.estop_file.display()) });
        }
        self.file_latched = present;
        let t = foresight_runtime::clock::seconds_since(self.start_ns, now_ns);
        while self.script.first().is_some_and(|(at, _)| *at <= t) {
            let (at, command) = self.script.remove(0);
            out.push(Request { command, source: format!("control script at {at} s") });
        }
        if let Some(rx) = &self.stdin {
            while let Ok(command) = rx.try_recv() {
                out.push(Request { command, source: "stdin".into() });
            }
        }
        if let Some(rx) = &self.window {
            while let Ok(command) = rx.try_recv() {
                out.push(Request { command, source: "window".into() });
            }
        }
        out
    }
}

fn spawn_stdin_reader() -> Receiver<Command> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            let Ok(line) = line else { break };
            match parse_line(&line) {
                // Stdin commands act when typed; a time is ignored.
                Ok(Some((_, c))) => {
                    if tx.send(c).is_err() {
                        break;
                    }
                }
                Ok(None) => {}
                Err(e) => tracing::warn!("stdin: {e}"),
            }
        }
    });
    rx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_parse_with_and_without_times() {
        assert_eq!(parse_line("estop").unwrap(), Some((None, Command::EStop)));
        assert_eq!(parse_line(" 2.5  teleop  # resume").unwrap(), Some((Some(2.5), Command::Teleop)));
        assert_eq!(parse_line("# nothing").unwrap(), None);
        assert!(parse_line("fly").unwrap_err().contains("known: estop"));
        assert!(parse_line("soon estop").unwrap_err().contains("not a time"));
        assert!(parse_line("1 2 estop").unwrap_err().contains("expected"));
        assert_eq!(
            parse_line("3 task stack the red cups").unwrap(),
            Some((Some(3.0), Command::Task("stack the red cups".into())))
        );
        assert!(parse_line("task").unwrap_err().contains("needs the task"));
    }

    #[test]
    fn a_bad_script_names_file_and_line() {
        let path = std::env::temp_dir().join(format!("foresight-control-{}.txt", std::process::id()));
        std::fs::write(&path, "1 hold\n2 teleop\n3 explode\n").unwrap();
        let err = format!("{:#}", read_script(&path).unwrap_err());
        assert!(
            err.ends_with(
                ":3: unknown command `explode` (known: estop, hold, teleop, policy, next, rerecord, discard, stop-recording, task)"
            ),
            "{err}"
        );
        std::fs::write(&path, "3 teleop\n1 estop\n").unwrap();
        assert_eq!(read_script(&path).unwrap(), vec![(1.0, Command::EStop), (3.0, Command::Teleop)]);
        std::fs::remove_file(&path).unwrap();
    }
}
