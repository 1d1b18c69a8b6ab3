//! Training-curve pictures on the [`Canvas`]: one line chart per series, no text (the machine
//! has no fonts). Axes carry five evenly spaced tick marks; the data ranges behind them are
//! returned (and written by the trainer next to each PNG) so the ticks can be read.

use super::canvas::{Canvas, Rgb};
use crate::error::Result;
use serde::Serialize;
use std::path::Path;

const WIDTH: usize = 640;
const HEIGHT: usize = 400;
const MARGIN: f64 = 40.0;
const BACKGROUND: Rgb = [255, 255, 255];
const AXIS: Rgb = [40, 40, 40];
const GRID: Rgb = [225, 225, 225];
const LINE: Rgb = [31, 119, 180];
pub const TICKS: usize = 5;

/// The data range a chart spans (ticks at even fractions of it).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ChartRange {
    pub x_min: f64,
    pub x_max: f64,
    pub y_min: f64,
    pub y_max: f64,
}

/// Draws `points` (x, y) as a line chart; non-finite points are skipped. `None` if there is
/// nothing finite to draw.
pub fn line_chart(points: &[(f64, f64)]) -> Option<(Canvas, ChartRange)> {
    let pts: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    if pts.is_empty() {
        return None;
    }
    let fold = |f: fn(f64, f64) -> f64, init: f64, pick: fn(&(f64, f64)) -> f64| {
        pts.iter().map(pick).fold(init, f)
    };
    let mut r = ChartRange {
        x_min: fold(f64::min, f64::INFINITY, |p| p.0),
        x_max: fold(f64::max, f64::NEG_INFINITY, |p| p.0),
        y_min: fold(f64::min, f64::INFINITY, |p| p.1),
        y_max: fold(f64::max, f64::NEG_INFINITY, |p| p.1),
    };
    if r.x_max <= r.x_min {
        r.x_max = r.x_min + 1.0;
    }
    if r.y_max <= r.y_min {
        let pad = r.y_min.abs().max(1.0) * 0.05;
        r.y_min -= pad;
        r.y_max += pad;
    }
    let mut c = Canvas::new(WIDTH, HEIGHT, BACKGROUND);
    let (w, h) = (WIDTH as f64, HEIGHT as f64);
    let (x0, x1, y0, y1) = (MARGIN, w - MARGIN / 2.0, h - MARGIN, MARGIN / 2.0);
    let px = |x: f64| x0 + (x - r.x_min) / (r.x_max - r.x_min) * (x1 - x0);
    let py = |y: f64| y0 + (y - r.y_min) / (r.y_max - r.y_min) * (y1 - y0);
    for k in 0..TICKS {
        let f = k as f64 / (TICKS - 1) as f64;
        let (gx, gy) = (x0 + f * (x1 - x0), y0 + f * (y1 - y0));
        c.line((gx, y0), (gx, y1), 1.0, GRID);
        c.line((x0, gy), (x1, gy), 1.0, GRID);
        c.line((gx, y0), (gx, y0 + 6.0), 2.0, AXIS);
        c.line((x0 - 6.0, gy), (x0, gy), 2.0, AXIS);
    }
    c.line((x0, y0), (x1, y0), 2.0, AXIS);
    c.line((x0, y0), (x0, y1), 2.0, AXIS);
    if pts.len() == 1 {
        c.disc(px(pts[0].0), py(pts[0].1), 3.0, LINE);
    }
    for pair in pts.windows(2) {
        c.line(
            (px(pair[0].0), py(pair[0].1)),
            (px(pair[1].0), py(pair[1].1)),
            2.0,
            LINE,
        );
    }
    Some((c, r))
}

/// Draws and saves a chart as PNG (atomically); returns its range, `None` if nothing to draw.
pub fn save_line_chart(points: &[(f64, f64)], path: &Path) -> Result<Option<ChartRange>> {
    match line_chart(points) {
        Some((canvas, range)) => {
            canvas.save_png(path)?;
            Ok(Some(range))
        }
        None => Ok(None),
    }
}
