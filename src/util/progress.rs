//! Progress bars for long work (on stderr; hidden when not wanted, e.g. under `check
//! --format json` or in tests).

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` units called `unit`, labelled `prefix` (cut to 9 characters); hidden when
/// `visible` is false.
pub fn bar(len: u64, prefix: &str, unit: &str, visible: bool) -> ProgressBar {
    let bar = if visible {
        ProgressBar::new(len)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{prefix:>9}} [{{bar:40}}] {{pos}}/{{len}} {unit} ({{elapsed}}, eta {{eta}})"
        ))
        .expect("static template")
        .progress_chars("=> "),
    );
    bar.set_prefix(prefix.chars().take(9).collect::<String>());
    bar
}

/// One line of progress on stderr, for work whose units finish far apart (a scenario, a
/// seed set): always printed, so a log without a terminal shows where the time goes.
pub fn line(msg: &str) {
    eprintln!("{msg}");
}
