//! Terminal progress bars for long commands: drawn on stderr when it is a terminal, hidden
//! otherwise (logs, CI, pipes stay clean).

use std::io::IsTerminal;

/// A bar of `total` units; `what` names them ("episodes", "env steps").
pub fn bar(total: u64, what: &str) -> indicatif::ProgressBar {
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(total);
    let template = format!("{{msg:>12}} [{{bar:40}}] {{pos}}/{{len}} {what}, {{per_sec}}, eta {{eta}}");
    if let Ok(style) = indicatif::ProgressStyle::with_template(&template) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}
