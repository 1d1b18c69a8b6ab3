//! The look of the progress bars of long work (collection, training, evaluation):
//! `{msg} [=====>    ] pos/len UNIT RATE eta T`, the rate rounded to what a reader can use
//! (`9466/s`, `89.2/s`, `0.53/s`, where indicatif's own `{per_sec}` prints `89.2477/s`).

use indicatif::{ProgressState, ProgressStyle};

/// A bar counting `unit`s (`rows`, `steps`, `env steps`, `episodes`). Off a terminal
/// ([`plain_lines`]) the same fields without the bar, with the share done and the time so far.
pub fn bar_style(unit: &str) -> ProgressStyle {
    styled(&format!(
        "{{msg}} {{bar}}{{pos}}/{{len}} {unit} {{rate}} {{times}}"
    ))
}

/// The sweeps' bar: trials done of the sweep, the trial summary as the message.
pub fn sweep_style() -> ProgressStyle {
    styled("sweep {bar}{pos}/{len} trials {msg} {times}")
}

/// `template` with `{bar}` the drawn bar (on a terminal) or nothing, `{times}` the ETA (and,
/// off a terminal, the share done and the elapsed time), and `{rate}` [`format_rate`]'s.
fn styled(template: &str) -> ProgressStyle {
    let plain = plain_lines();
    let template = template
        .replace("{bar}", if plain { "" } else { "[{bar:30}] " })
        .replace(
            "{times}",
            if plain {
                "({percent}%) elapsed {elapsed} eta {eta}"
            } else {
                "eta {eta}"
            },
        );
    ProgressStyle::with_template(&template)
        .expect("a static template")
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

/// Whether progress shows as plain lines on stdout rather than as bars: when stderr (where
/// the bars draw) is not a terminal — a Slurm job, `2> file`, a pipe — indicatif would draw
/// nothing, and a long run's log would stay silent until its end. `SUBGOAL_PROGRESS=plain` or
/// `=bars` overrides the guess.
pub fn plain_lines() -> bool {
    use std::io::IsTerminal;
    match std::env::var("SUBGOAL_PROGRESS").as_deref() {
        Ok("plain") => true,
        Ok("bars") => false,
        _ => !std::io::stderr().is_terminal(),
    }
}

/// Seconds between two plain progress lines of one bar: `SUBGOAL_PROGRESS_SECONDS` (0 prints
/// every update), 10 by default.
pub fn plain_interval() -> std::time::Duration {
    let secs = std::env::var("SUBGOAL_PROGRESS_SECONDS")
        .ok()
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .unwrap_or(10.0);
    std::time::Duration::from_secs_f64(secs)
}

/// Where progress draws: the terminal's stderr, or [`PlainLines`] (see [`plain_lines`]).
pub fn draw_target() -> indicatif::ProgressDrawTarget {
    if plain_lines() {
        indicatif::ProgressDrawTarget::term_like_with_hz(
            Box::new(PlainLines::new(plain_interval())),
            4,
        )
    } else {
        indicatif::ProgressDrawTarget::stderr()
    }
}

/// A progress bar of `len` units drawing to [`draw_target`].
pub fn new_bar(len: u64) -> indicatif::ProgressBar {
    indicatif::ProgressBar::with_draw_target(Some(len), draw_target())
}

/// A group of bars drawing to [`draw_target`] (side by side on a terminal; off one, each
/// bar's line in turn).
pub fn new_group() -> indicatif::MultiProgress {
    indicatif::MultiProgress::with_draw_target(draw_target())
}

/// A "terminal" that prints what indicatif draws as plain lines on stdout, at most once per
/// interval: no cursor moves, no colours, no carriage returns, so a log file reads top to
/// bottom. The state drawn last before a bar is cleared (a finished run's final numbers) is
/// printed even when it came inside the interval.
#[derive(Debug)]
pub struct PlainLines {
    interval: std::time::Duration,
    state: std::sync::Mutex<PlainState>,
}

#[derive(Debug, Default)]
struct PlainState {
    /// Lines of the draw in progress.
    drawing: Vec<String>,
    partial: String,
    /// The last draw that was not printed (inside the interval).
    held: Vec<String>,
    last_printed: Option<std::time::Instant>,
    printed: Vec<String>,
}

impl PlainLines {
    pub fn new(interval: std::time::Duration) -> Self {
        Self {
            interval,
            state: Default::default(),
        }
    }

    fn with_state<T>(&self, f: impl FnOnce(&mut PlainState) -> T) -> T {
        // A poisoned lock only means a panic elsewhere mid-draw; the text is still usable.
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut s)
    }
}

/// Removes ANSI escape sequences (styled templates) from a drawn line.
fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            // CSI: ESC [ parameters final-byte (0x40..=0x7e).
            if chars.next() == Some('[') {
                for c in chars.by_ref() {
                    if ('@'..='~').contains(&c) {
                        break;
                    }
                }
            }
        } else if c != '\r' {
            out.push(c);
        }
    }
    out
}

impl Drop for PlainLines {
    // A bar dropped without a clear still says where it ended.
    fn drop(&mut self) {
        use std::io::Write;
        let held = self.with_state(|st| std::mem::take(&mut st.held));
        let mut stdout = std::io::stdout().lock();
        for line in held {
            let _ = writeln!(stdout, "{}", line.trim_end());
        }
        let _ = stdout.flush();
    }
}

impl indicatif::TermLike for PlainLines {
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
        self.with_state(|st| {
            let line = std::mem::take(&mut st.partial) + s;
            st.drawing.push(strip_ansi(&line));
        });
        Ok(())
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        self.with_state(|st| st.partial.push_str(s));
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        self.with_state(|st| st.partial.clear());
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        use std::io::Write;
        let out = self.with_state(|st| {
            if !st.partial.is_empty() {
                let line = std::mem::take(&mut st.partial);
                st.drawing.push(strip_ansi(&line));
            }
            let drawn: Vec<String> = std::mem::take(&mut st.drawing)
                .into_iter()
                .filter(|l| !l.trim().is_empty())
                .collect();
            // A clear (the bar finished or paused): print what was held back, once.
            let lines = if drawn.is_empty() {
                std::mem::take(&mut st.held)
            } else if st.last_printed.is_none_or(|t| t.elapsed() >= self.interval) {
                st.held.clear();
                drawn
            } else {
                st.held = drawn;
                Vec::new()
            };
            // The same state twice in a row (a redraw without progress) prints once.
            if lines.is_empty() || lines == st.printed {
                return Vec::new();
            }
            st.last_printed = Some(std::time::Instant::now());
            st.printed = lines.clone();
            lines
        });
        if !out.is_empty() {
            let mut stdout = std::io::stdout().lock();
            for line in out {
                writeln!(stdout, "{}", line.trim_end())?;
            }
            stdout.flush()?;
        }
        Ok(())
    }
}

/// The training progress bar (hidden with `quiet`), positioned at `start`.
pub fn progress_bar(
    quiet: bool,
    total: u64,
    start: u64,
    message: String,
) -> indicatif::ProgressBar {
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        new_bar(total)
    };
    bar.set_style(bar_style("steps"));
    bar.set_message(message);
    bar.set_position(start);
    bar.reset_eta();
    bar
}
