//! Rendering: a figure is rows of time-series panels, drawn with plotters into a PNG. Text uses
//! DejaVu Sans embedded in the binary (plotters' `ab_glyph` backend), so nothing depends on the
//! fonts or font libraries of the machine.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

/// Width and height of every figure, px.
pub const FIGURE_SIZE: (u32, u32) = (1600, 1000);
/// At most this many points of one line segment are drawn (min/max per bucket beyond that).
const MAX_POINTS: usize = 4000;
/// DejaVu Sans 2.37 (Bitstream Vera license, `assets/DejaVuSans-LICENSE.txt`).
static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// Colours: the truth, the observer, the constrained model, and one per leg (FR, FL, BR, BL).
pub const TRUTH: RGBColor = RGBColor(0, 0, 0);
/// The momentum observer / the estimate.
pub const OBSERVER: RGBColor = RGBColor(31, 119, 180);
/// The constrained model / the reference.
pub const MODEL: RGBColor = RGBColor(255, 127, 14);
/// A limit (mu, h = 0).
pub const LIMIT: RGBColor = RGBColor(214, 39, 40);
/// One colour per leg.
pub const LEG: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

/// One line of a panel: gaps split it into segments.
#[derive(Debug, Clone)]
pub struct Line {
    /// Legend text.
    pub label: String,
    /// Colour.
    pub color: RGBColor,
    /// Dashed instead of solid.
    pub dashed: bool,
    /// Stroke width, px.
    pub width: u32,
    /// Continuous pieces of (t, y).
    pub segments: Vec<Vec<(f64, f64)>>,
}

impl Line {
    /// A solid line, 1 px wide, with no points yet. (plotters joins wider polylines with mitres:
    /// the zig-zag of dense data, or of the min/max decimation, would draw spikes far outside
    /// the panel.)
    pub fn new(label: impl Into<String>, color: RGBColor) -> Line {
        Line {
            label: label.into(),
            color,
            dashed: false,
            width: 1,
            segments: vec![Vec::new()],
        }
    }
    /// Dashed.
    pub fn dashed(mut self) -> Line {
        self.dashed = true;
        self
    }
    /// Appends a point to the current segment; a non-finite `y` ends the segment (a gap).
    pub fn push(&mut self, t: f64, y: f64) {
        if !y.is_finite() {
            self.gap();
            return;
        }
        if let Some(s) = self.segments.last_mut() {
            s.push((t, y));
        }
    }
    /// Ends the current segment.
    pub fn gap(&mut self) {
        if self.segments.last().is_some_and(|s| !s.is_empty()) {
            self.segments.push(Vec::new());
        }
    }
    /// A horizontal line at `y` over `[t0, t1]`, 2 px wide.
    pub fn horizontal(mut self, y: f64, t0: f64, t1: f64) -> Line {
        self.width = 2;
        self.push(t0, y);
        self.push(t1, y);
        self
    }
    pub(crate) fn points(&self) -> impl Iterator<Item = &(f64, f64)> {
        self.segments.iter().flatten()
    }
}

/// One subplot: quantities over time.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Caption.
    pub title: String,
    /// Y axis description with unit.
    pub y_label: String,
    /// The lines.
    pub lines: Vec<Line>,
    /// Fixed y range (values outside are drawn at its edge); `None`: fit every point.
    pub y_range: Option<(f64, f64)>,
}

impl Panel {
    /// A panel that fits its data.
    pub fn new(title: impl Into<String>, y_label: impl Into<String>, lines: Vec<Line>) -> Panel {
        Panel {
            title: title.into(),
            y_label: y_label.into(),
            lines,
            y_range: None,
        }
    }
    /// With a fixed y range.
    pub fn y_range(mut self, lo: f64, hi: f64) -> Panel {
        self.y_range = Some((lo, hi));
        self
    }
    fn fitted_range(&self) -> (f64, f64) {
        if let Some(r) = self.y_range {
            return r;
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &(_, y) in self.lines.iter().flat_map(|l| l.points()) {
            lo = lo.min(y);
            hi = hi.max(y);
        }
        if !lo.is_finite() {
            return (-1.0, 1.0);
        }
        let span = hi - lo;
        let pad = if span > 1e-9 * (1.0 + lo.abs().max(hi.abs())) {
            0.06 * span
        } else if lo.abs() > 1e-6 {
            0.05 * lo.abs()
        } else {
            0.01
        };
        (lo - pad, hi + pad)
    }
}

fn font() -> Result<(), String> {
    static DONE: OnceLock<Result<(), String>> = OnceLock::new();
    DONE.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .map_err(|_| "the embedded font does not load".to_string())
    })
    .clone()
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Draws `rows` of panels under `title` into the PNG `path` ([`FIGURE_SIZE`]), time axis
/// `[0, t_end]` s on every panel.
pub fn figure(path: &Path, title: &str, t_end: f64, rows: &[Vec<Panel>]) -> Result<(), String> {
    font()?;
    let root = BitMapBackend::new(path, FIGURE_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let body = root
        .margin(10, 4, 4, 8)
        .titled(title, (FAMILY, 28))
        .map_err(err)?;
    let t_end = if t_end.is_finite() && t_end > 0.0 {
        t_end
    } else {
        1.0
    };
    for (row, area) in rows.iter().zip(body.split_evenly((rows.len().max(1), 1))) {
        for (panel, cell) in row.iter().zip(area.split_evenly((1, row.len().max(1)))) {
            draw_panel(&cell, panel, t_end)?;
        }
    }
    root.present().map_err(err)
}

fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    p: &Panel,
    t_end: f64,
) -> Result<(), String> {
    let (y0, y1) = p.fitted_range();
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, (FAMILY, 19))
        .margin(10)
        .x_label_area_size(42)
        .y_label_area_size(78)
        .build_cartesian_2d(0.0..t_end, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(p.y_label.as_str())
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 15))
        .light_line_style(RGBColor(238, 238, 238))
        .bold_line_style(RGBColor(210, 210, 210))
        .x_labels(8)
        .y_labels(6)
        .draw()
        .map_err(err)?;
    let clamp = |(t, y): (f64, f64)| (t, y.clamp(y0, y1));
    for line in &p.lines {
        let style = ShapeStyle::from(line.color).stroke_width(line.width);
        let mut labelled = false;
        for seg in line.segments.iter().filter(|s| !s.is_empty()) {
            let pts: Vec<(f64, f64)> = decimate(seg).into_iter().map(clamp).collect();
            let anno = if line.dashed {
                chart
                    .draw_series(DashedLineSeries::new(pts, 8, 5, style))
                    .map_err(err)?
            } else {
                chart
                    .draw_series(LineSeries::new(pts, style))
                    .map_err(err)?
            };
            if !labelled {
                labelled = true;
                anno.label(line.label.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], style.stroke_width(3))
                });
            }
        }
    }
    if p.lines.iter().any(|l| l.points().next().is_some()) {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.7))
            .border_style(RGBColor(160, 160, 160))
            .label_font((FAMILY, 14))
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// At most [`MAX_POINTS`] points: the minimum and the maximum of each bucket, in time order, so
/// that short peaks (touchdown impulses) survive.
fn decimate(seg: &[(f64, f64)]) -> Vec<(f64, f64)> {
    if seg.len() <= MAX_POINTS {
        return seg.to_vec();
    }
    let buckets = MAX_POINTS / 2;
    let mut out = Vec::with_capacity(MAX_POINTS);
    for b in 0..buckets {
        let chunk = &seg[b * seg.len() / buckets..(b + 1) * seg.len() / buckets];
        let (mut imin, mut imax) = (0, 0);
        for (i, p) in chunk.iter().enumerate() {
            if p.1 < chunk[imin].1 {
                imin = i;
            }
            if p.1 > chunk[imax].1 {
                imax = i;
            }
        }
        if chunk.is_empty() {
            continue;
        }
        out.push(chunk[imin.min(imax)]);
        if imin != imax {
            out.push(chunk[imin.max(imax)]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_peaks_and_the_order() {
        let seg: Vec<(f64, f64)> = (0..100_000)
            .map(|i| (i as f64, if i == 54_321 { 50.0 } else { 0.0 }))
            .collect();
        let d = decimate(&seg);
        assert!(d.len() <= MAX_POINTS);
        assert!(d.contains(&(54_321.0, 50.0)));
        assert!(d.windows(2).all(|w| w[0].0 < w[1].0));
        assert_eq!(decimate(&seg[..10]), seg[..10].to_vec());
    }

    #[test]
    fn a_non_finite_value_splits_a_line() {
        let mut l = Line::new("x", TRUTH);
        l.push(0.0, 1.0);
        l.push(1.0, f64::INFINITY);
        l.push(2.0, 2.0);
        l.gap();
        l.gap();
        assert_eq!(l.segments, vec![vec![(0.0, 1.0)], vec![(2.0, 2.0)], vec![]]);
    }

    #[test]
    fn a_flat_panel_still_has_a_range() {
        let p = Panel::new(
            "p",
            "y",
            vec![Line::new("a", TRUTH).horizontal(3.0, 0.0, 1.0)],
        );
        let (lo, hi) = p.fitted_range();
        assert!(lo < 3.0 && hi > 3.0);
        assert_eq!(Panel::new("p", "y", vec![]).fitted_range(), (-1.0, 1.0));
    }
}
