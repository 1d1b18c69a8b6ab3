//! The look of the progress bars of long work (collection, training, evaluation):
//! `{msg} [=====>    ] pos/len UNIT RATE eta T`, the rate rounded to what a reader can use
//! (`9466/s`, `89.2/s`, `0.53/s`, where indicatif's own `{per_sec}` prints `89.2477/s`).

use indicatif::{ProgressState, ProgressStyle};

/// A bar counting `unit`s (`rows`, `steps`, `env steps`, `episodes`).
pub fn bar_style(unit: &str) -> ProgressStyle {
    ProgressStyle::with_template(&format!(
        "{{msg}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{rate}} eta {{eta}}"
    ))
    .expect("a static template with one unit word")
    .with_key(
        "rate",
        |state: &ProgressState, w: &mut dyn std::fmt::Write| {
            let _ = w.write_str(&format_rate(state.per_sec()));
        },
    )
    .progress_chars("=> ")
}

/// A per-second rate with as many digits as are useful: `9466/s`, `89.2/s`, `0.53/s`.
pub fn format_rate(per_sec: f64) -> String {
    if !per_sec.is_finite() {
        "-/s".into()
    } else if per_sec >= 100.0 {
        format!("{per_sec:.0}/s")
    } else if per_sec >= 1.0 {
        format!("{per_sec:.1}/s")
    } else {
        format!("{per_sec:.2}/s")
    }
}
