//! Line charts: a title, five labelled ticks per axis, one line per series (optionally over a
//! shaded band, e.g. ± std over seeds) and a legend when there are several (`subgoal compare`
//! overlays runs). One drawing, two surfaces: the raster [`Canvas`] (PNG, text in the built-in
//! bitmap font, `font.rs`, which has capitals only) and an SVG document (vector, text as text
//! in its own case, for papers and slides); [`save_chart`] writes both. The data ranges behind
//! the ticks are also returned (and written by the trainer next to each PNG) for exact values.

use super::canvas::{Canvas, Rgb};
use super::font::{text_height, text_width};
use crate::error::Result;
use serde::Serialize;
use std::path::Path;

const WIDTH: usize = 640;
const HEIGHT: usize = 400;
/// Plot area insets: room for the y tick labels on the left, the title on top.
const LEFT: f64 = 76.0;
const RIGHT: f64 = 20.0;
const TOP: f64 = 34.0;
const BOTTOM: f64 = 34.0;
const TEXT_SCALE: i64 = 2;
const BACKGROUND: Rgb = [255, 255, 255];
const AXIS: Rgb = [40, 40, 40];
const GRID: Rgb = [225, 225, 225];
/// Series colours in order (matplotlib's first five).
pub const PALETTE: [Rgb; 5] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
];
pub const TICKS: usize = 5;

/// The data range a chart spans (ticks at even fractions of it).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ChartRange {
    pub x_min: f64,
    pub x_max: f64,
    pub y_min: f64,
    pub y_max: f64,
}

/// One line of a chart; non-finite points are skipped.
pub struct Series<'a> {
    pub name: &'a str,
    pub points: &'a [(f64, f64)],
    /// A band `(x, low, high)` shaded under the line in a light shade of its colour (empty:
    /// none).
    pub band: &'a [(f64, f64, f64)],
}

/// `color` mixed with white: a band's shade.
fn light(color: Rgb) -> Rgb {
    color.map(|c| (c as u16 + 3 * 255).div_euclid(4) as u8)
}

/// A tick value as short text: `k`/`M` suffixes for large magnitudes, and as many decimals as
/// the tick spacing `step` needs to tell neighbouring ticks apart.
pub fn tick_label(value: f64, step: f64) -> String {
    let (scaled, step, suffix) = match value.abs().max(step.abs()) {
        m if m >= 1e6 => (value / 1e6, step / 1e6, "M"),
        m if m >= 1e4 => (value / 1e3, step / 1e3, "k"),
        _ => (value, step, ""),
    };
    let decimals = if step > 0.0 && step < 1.0 {
        (-step.log10()).ceil().clamp(0.0, 4.0) as usize
    } else {
        0
    };
    let text = format!("{scaled:.decimals$}");
    // "-0" reads as a different number from its neighbours' "0".
    let text = if text
        .trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        text.trim_start_matches('-').to_string()
    } else {
        text
    };
    format!("{text}{suffix}")
}

/// What a chart draws on; coordinates in pixels of a WIDTH × HEIGHT picture, y down.
trait Surface {
    fn line(&mut self, a: (f64, f64), b: (f64, f64), thickness: f64, color: Rgb);
    fn disc(&mut self, cx: f64, cy: f64, radius: f64, color: Rgb);
    fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: Rgb);
    /// `text` with its top-left corner at (x, y), [`TEXT_SCALE`]-sized.
    fn text(&mut self, x: i64, y: i64, text: &str, color: Rgb);
}

impl Surface for Canvas {
    fn line(&mut self, a: (f64, f64), b: (f64, f64), thickness: f64, color: Rgb) {
        Canvas::line(self, a, b, thickness, color)
    }
    fn disc(&mut self, cx: f64, cy: f64, radius: f64, color: Rgb) {
        Canvas::disc(self, cx, cy, radius, color)
    }
    fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: Rgb) {
        Canvas::fill_rect(self, x0, y0, x1, y1, color)
    }
    fn text(&mut self, x: i64, y: i64, text: &str, color: Rgb) {
        Canvas::text(self, x, y, text, TEXT_SCALE, color)
    }
}

/// An SVG document being drawn.
struct Svg(String);

fn hex(c: Rgb) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

impl Svg {
    fn new() -> Self {
        Svg(format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{WIDTH}\" height=\"{HEIGHT}\" \
             viewBox=\"0 0 {WIDTH} {HEIGHT}\" font-family=\"DejaVu Sans, Helvetica, Arial, sans-serif\">\n\
             <rect width=\"100%\" height=\"100%\" fill=\"{}\"/>\n",
            hex(BACKGROUND)
        ))
    }
    fn finish(mut self) -> String {
        self.0.push_str("</svg>\n");
        self.0
    }
}

impl Surface for Svg {
    fn line(&mut self, a: (f64, f64), b: (f64, f64), thickness: f64, color: Rgb) {
        self.0.push_str(&format!(
            "<line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"{}\" \
             stroke-width=\"{thickness}\" stroke-linecap=\"round\"/>\n",
            a.0,
            a.1,
            b.0,
            b.1,
            hex(color)
        ));
    }
    fn disc(&mut self, cx: f64, cy: f64, radius: f64, color: Rgb) {
        self.0.push_str(&format!(
            "<circle cx=\"{cx:.1}\" cy=\"{cy:.1}\" r=\"{radius}\" fill=\"{}\"/>\n",
            hex(color)
        ));
    }
    fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: Rgb) {
        self.0.push_str(&format!(
            "<rect x=\"{x0}\" y=\"{y0}\" width=\"{}\" height=\"{}\" fill=\"{}\"/>\n",
            x1 - x0,
            y1 - y0,
            hex(color)
        ));
    }
    fn text(&mut self, x: i64, y: i64, text: &str, color: Rgb) {
        // The bitmap font's line box: anchor the text's top edge as the PNG's.
        self.0.push_str(&format!(
            "<text x=\"{x}\" y=\"{}\" font-size=\"{}\" fill=\"{}\">{}</text>\n",
            y + text_height(TEXT_SCALE),
            text_height(TEXT_SCALE) + 1,
            hex(color),
            xml_escape(text)
        ));
    }
}

/// Draws the series under `title` as PNG pixels. `None` if no series has a finite point.
pub fn chart(title: &str, series: &[Series<'_>]) -> Option<(Canvas, ChartRange)> {
    let mut c = Canvas::new(WIDTH, HEIGHT, BACKGROUND);
    let r = draw(title, series, &mut c)?;
    Some((c, r))
}

/// [`chart`] as an SVG document.
pub fn chart_svg(title: &str, series: &[Series<'_>]) -> Option<(String, ChartRange)> {
    let mut svg = Svg::new();
    let r = draw(title, series, &mut svg)?;
    Some((svg.finish(), r))
}

fn draw(title: &str, series: &[Series<'_>], c: &mut dyn Surface) -> Option<ChartRange> {
    let finite: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|s| {
            s.points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect()
        })
        .collect();
    // Band edges count towards the range like points do.
    let edges: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.band.iter().flat_map(|&(x, lo, hi)| [(x, lo), (x, hi)]))
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let all = || finite.iter().flatten().chain(&edges);
    finite.iter().flatten().next()?;
    let fold = |f: fn(f64, f64) -> f64, init: f64, pick: fn(&(f64, f64)) -> f64| {
        all().map(pick).fold(init, f)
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
    let (w, h) = (WIDTH as f64, HEIGHT as f64);
    let (x0, x1, y0, y1) = (LEFT, w - RIGHT, h - BOTTOM, TOP);
    let px = |x: f64| x0 + (x - r.x_min) / (r.x_max - r.x_min) * (x1 - x0);
    let py = |y: f64| y0 + (y - r.y_min) / (r.y_max - r.y_min) * (y1 - y0);
    let s = TEXT_SCALE;
    let (x_step, y_step) = (
        (r.x_max - r.x_min) / (TICKS - 1) as f64,
        (r.y_max - r.y_min) / (TICKS - 1) as f64,
    );
    for k in 0..TICKS {
        let f = k as f64 / (TICKS - 1) as f64;
        let (gx, gy) = (x0 + f * (x1 - x0), y0 + f * (y1 - y0));
        c.line((gx, y0), (gx, y1), 1.0, GRID);
        c.line((x0, gy), (x1, gy), 1.0, GRID);
        c.line((gx, y0), (gx, y0 + 6.0), 2.0, AXIS);
        c.line((x0 - 6.0, gy), (x0, gy), 2.0, AXIS);
        let xl = tick_label(r.x_min + f * (r.x_max - r.x_min), x_step);
        let xw = text_width(&xl, s);
        // The last label ends at the plot's right edge rather than past the canvas.
        let left = (gx as i64 - xw / 2).min(WIDTH as i64 - 2 - xw);
        c.text(left, y0 as i64 + 9, &xl, AXIS);
        let yl = tick_label(r.y_min + f * (r.y_max - r.y_min), y_step);
        let yw = text_width(&yl, s);
        c.text(
            x0 as i64 - 10 - yw,
            gy as i64 - text_height(s) / 2,
            &yl,
            AXIS,
        );
    }
    c.line((x0, y0), (x1, y0), 2.0, AXIS);
    c.line((x0, y0), (x0, y1), 2.0, AXIS);
    c.text(x0 as i64, 8, title, AXIS);
    // Bands first, so every line stays visible over them: one vertical stroke per pixel
    // column between the interpolated edges.
    for (i, band) in series.iter().map(|s| s.band).enumerate() {
        let shade = light(PALETTE[i % PALETTE.len()]);
        for pair in band.windows(2) {
            let [(xa, la, ha), (xb, lb, hb)] = [pair[0], pair[1]];
            if ![xa, la, ha, xb, lb, hb].iter().all(|v| v.is_finite()) {
                continue;
            }
            let (ca, cb) = (px(xa), px(xb));
            let mut col = ca.floor();
            while col <= cb {
                let t = if cb > ca {
                    ((col - ca) / (cb - ca)).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (lo, hi) = (la + t * (lb - la), ha + t * (hb - ha));
                c.line((col, py(lo)), (col, py(hi)), 1.0, shade);
                col += 1.0;
            }
        }
    }
    for (i, pts) in finite.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        if pts.len() == 1 {
            c.disc(px(pts[0].0), py(pts[0].1), 3.0, color);
        }
        for pair in pts.windows(2) {
            c.line(
                (px(pair[0].0), py(pair[0].1)),
                (px(pair[1].0), py(pair[1].1)),
                2.0,
                color,
            );
        }
    }
    if series.len() > 1 {
        // The legend, on a white box over the lines, goes in the corner of the plot area
        // that hides the fewest points of the lines (segments sampled every few pixels), the
        // top-left one on a tie.
        let row = text_height(s) + 6;
        let wide = series
            .iter()
            .map(|x| text_width(x.name, s))
            .max()
            .unwrap_or(0);
        let (bw, bh) = (30 + wide + 8, row * series.len() as i64 + 4);
        let corners = [
            (x0 as i64 + 10, y1 as i64 + 8),
            (x1 as i64 - 10 - bw + 4, y1 as i64 + 8),
            (x0 as i64 + 10, y0 as i64 - 8 - bh + 4),
            (x1 as i64 - 10 - bw + 4, y0 as i64 - 8 - bh + 4),
        ];
        let mut samples = Vec::new();
        for pts in &finite {
            for pair in pts.windows(2) {
                let (a, b) = (
                    (px(pair[0].0), py(pair[0].1)),
                    (px(pair[1].0), py(pair[1].1)),
                );
                let n = ((b.0 - a.0).hypot(b.1 - a.1) / 4.0).ceil().max(1.0) as usize;
                samples.extend((0..=n).map(|k| {
                    let t = k as f64 / n as f64;
                    (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
                }));
            }
            samples.extend(pts.iter().map(|p| (px(p.0), py(p.1))));
        }
        let hidden = |&(lx, ly): &(i64, i64)| {
            samples
                .iter()
                .filter(|(x, y)| {
                    (lx - 4) as f64 <= *x
                        && *x <= (lx - 4 + bw) as f64
                        && (ly - 4) as f64 <= *y
                        && *y <= (ly - 4 + bh) as f64
                })
                .count()
        };
        let (lx, ly) = corners
            .iter()
            .copied()
            .min_by_key(|c| hidden(c))
            .expect("four corners");
        c.fill_rect(
            lx - 4,
            ly - 4,
            lx + 30 + wide + 4,
            ly + row * series.len() as i64,
            BACKGROUND,
        );
        for (i, x) in series.iter().enumerate() {
            let (color, top) = (PALETTE[i % PALETTE.len()], ly + i as i64 * row);
            let mid = (top + text_height(s) / 2) as f64;
            c.line((lx as f64, mid), (lx as f64 + 22.0, mid), 3.0, color);
            c.text(lx + 30, top, x.name, AXIS);
        }
    }
    Some(r)
}

/// One series under `title`, drawn and saved as PNG (atomically); returns its range, `None`
/// if there is nothing finite to draw.
pub fn save_line_chart(
    title: &str,
    points: &[(f64, f64)],
    path: &Path,
) -> Result<Option<ChartRange>> {
    save_chart(
        title,
        &[Series {
            name: title,
            points,
            band: &[],
        }],
        path,
    )
}

/// [`chart`] saved as PNG at `path` and as SVG beside it (`.svg`), both atomically; returns
/// its range, `None` if nothing to draw.
pub fn save_chart(title: &str, series: &[Series<'_>], path: &Path) -> Result<Option<ChartRange>> {
    match (chart(title, series), chart_svg(title, series)) {
        (Some((canvas, range)), Some((svg, _))) => {
            canvas.save_png(path)?;
            crate::files::write_atomic(&path.with_extension("svg"), svg.as_bytes())?;
            Ok(Some(range))
        }
        _ => Ok(None),
    }
}
