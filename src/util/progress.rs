//! Progress for long work, on stderr: a bar on a terminal; without one (CI logs, pipes) one
//! plain line per finished unit of work, with the elapsed time and an estimate of the rest,
//! so a log shows where the time goes. Hidden when not wanted (e.g. under `check --format
//! json`, or in tests).

use std::io::IsTerminal;
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle, TermLike};

/// A bar of `len` units called `unit`, labelled `prefix` (cut to 9 characters on a terminal);
/// hidden when `visible` is false; lines instead of a bar when stderr is not a terminal.
pub fn bar(len: u64, prefix: &str, unit: &str, visible: bool) -> ProgressBar {
    if !visible {
        return ProgressBar::hidden();
    }
    if std::io::stderr().is_terminal() {
        let bar = ProgressBar::new(len);
        bar.set_style(
            ProgressStyle::with_template(&format!(
                "{{prefix:>9}} [{{bar:40}}] {{pos}}/{{len}} {unit} ({{elapsed}}, eta {{eta}})"
            ))
            .expect("static template")
            .progress_chars("=> "),
        );
        bar.set_prefix(prefix.chars().take(9).collect::<String>());
        return bar;
    }
    let bar = ProgressBar::with_draw_target(
        Some(len),
        ProgressDrawTarget::term_like(Box::new(LineLog::default())),
    );
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{prefix}}: {{pos}}/{{len}} {unit} done ({{elapsed_precise}} elapsed, about {{eta}} left)"
        ))
        .expect("static template"),
    );
    bar.set_prefix(prefix.to_string());
    bar
}

/// A [`TermLike`] that prints each drawn state of a bar as one line, once per position: a
/// redraw at the same position (indicatif redraws on every tick) prints nothing.
#[derive(Debug, Default)]
struct LineLog {
    pending: Mutex<String>,
    last: Mutex<String>,
}

impl TermLike for LineLog {
    fn width(&self) -> u16 {
        160
    }
    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        self.write_str(s)
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        self.pending
            .lock()
            .expect("no panic while logging")
            .push_str(s);
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        let line = std::mem::take(&mut *self.pending.lock().expect("no panic while logging"));
        let line = line.trim();
        // The position, without the times that change on every redraw.
        let key = line.split(" (").next().unwrap_or(line).to_string();
        let mut last = self.last.lock().expect("no panic while logging");
        if !line.is_empty() && key != *last {
            eprintln!("{line}");
            *last = key;
        }
        Ok(())
    }
}

/// One line of progress on stderr, for work whose units finish far apart (a scenario, a
/// seed set): always printed, so a log without a terminal shows where the time goes.
pub fn line(msg: &str) {
    eprintln!("{msg}");
}
