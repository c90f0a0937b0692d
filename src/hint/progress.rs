//! Progress bars for long work (training, dataset conversion, generation, evaluation).
//!
//! On a terminal this is an ordinary indicatif bar with rate, ETA and a message (the
//! loss). When standard error is not a terminal — a job under `nohup`, a CI log, output
//! piped to a file — indicatif would draw nothing at all, so the bar is drawn instead as
//! one plain line every [`LOG_EVERY`] (and once more when it finishes): a log shows how
//! far a run has got without thousands of redraws.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle, TermLike};
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// How often a bar writes a line when standard error is not a terminal.
pub const LOG_EVERY: Duration = Duration::from_secs(15);

/// A bar over `total` items of `unit` (e.g. "steps", "windows") starting at `start`, with
/// elapsed time, position, rate, ETA and the message.
pub fn bar(total: u64, start: u64, unit: &str) -> ProgressBar {
    let template = format!(
        "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{per_sec}} ETA {{eta}} {{msg}}"
    );
    let style = ProgressStyle::with_template(&template)
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    let bar = if std::io::stderr().is_terminal() {
        ProgressBar::new(total)
    } else {
        ProgressBar::with_draw_target(
            Some(total),
            ProgressDrawTarget::term_like(Box::new(LineLog::new(LOG_EVERY))),
        )
    };
    bar.set_style(style);
    bar.set_position(start);
    bar
}

/// Finishes `bar` and drops it, so that a plain-line log writes its final state now,
/// before whatever the caller prints next.
pub fn finish(bar: ProgressBar) {
    bar.finish();
    drop(bar);
}

/// A `TermLike` that turns redraws into at most one standard-error line per period; the
/// last drawn state is written when it is dropped, so the final figures always appear.
#[derive(Debug)]
struct LineLog {
    every: Duration,
    state: Mutex<LineState>,
}

#[derive(Debug)]
struct LineState {
    /// The line being drawn.
    line: String,
    /// The last complete line that was not written.
    unwritten: Option<String>,
    last: Option<Instant>,
}

impl LineLog {
    fn new(every: Duration) -> LineLog {
        LineLog {
            every,
            state: Mutex::new(LineState {
                line: String::new(),
                unwritten: None,
                last: None,
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, LineState> {
        // A poisoned lock only means another thread panicked while drawing; the text
        // is still usable.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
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
        self.lock().line.push_str(s);
        Ok(())
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        self.lock().line.push_str(s);
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        let mut st = self.lock();
        let line = std::mem::take(&mut st.line);
        if line.trim().is_empty() {
            return Ok(());
        }
        let due = st.last.is_none_or(|t| t.elapsed() >= self.every);
        if due {
            eprintln!("{}", line.trim_end());
            st.last = Some(Instant::now());
            st.unwritten = None;
        } else {
            st.unwritten = Some(line);
        }
        Ok(())
    }
}

impl Drop for LineLog {
    fn drop(&mut self) {
        if let Some(line) = self.lock().unwritten.take() {
            eprintln!("{}", line.trim_end());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_log_throttles_and_keeps_the_last_state() {
        let log = LineLog::new(Duration::from_secs(3600));
        for i in 0..5 {
            log.write_str(&format!("step {i}")).unwrap();
            log.flush().unwrap();
        }
        let st = log.lock();
        // The first draw was written, the rest throttled; the newest is kept for the end.
        assert!(st.last.is_some());
        assert_eq!(st.unwritten.as_deref(), Some("step 4"));
    }
}
