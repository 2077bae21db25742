//! The figures' drawing: geometry, series, markers, the legend and the
//! chart frame, shared by the run figures and the experiments' charts.

use super::*;
use swarm_common::math::{atan2, cos, hypot, sin, sin_cos};

// Geometry
// ---------------------------------------------------------------------------------------------

pub(super) fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    hypot(a.0 - b.0, a.1 - b.1)
}

/// Eigen-decomposition of the symmetric 2x2 matrix [[xx, xy], [xy, yy]]: (largest eigenvalue,
/// smallest eigenvalue, angle of the largest one's eigenvector from the x axis). Negative
/// eigenvalues (from rounding) are clamped to zero.
pub(super) fn cov_axes([xx, xy, yy]: [f64; 3]) -> (f64, f64, f64) {
    let mean = 0.5 * (xx + yy);
    let radius = hypot(0.5 * (xx - yy), xy);
    let angle = 0.5 * atan2(2.0 * xy, xx - yy);
    ((mean + radius).max(0.0), (mean - radius).max(0.0), angle)
}

/// Closed polyline of the ellipse {p : (p - c)^T cov^-1 (p - c) = k^2}.
pub(super) fn ellipse(center: (f64, f64), cov: [f64; 3], k: f64) -> Vec<(f64, f64)> {
    pub(super) const N: usize = 64;
    let (l1, l2, angle) = cov_axes(cov);
    let (a, b) = (k * l1.sqrt(), k * l2.sqrt());
    let (s, c) = sin_cos(angle);
    (0..=N)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / N as f64;
            let (u, v) = (a * cos(t), b * sin(t));
            (center.0 + c * u - s * v, center.1 + s * u + c * v)
        })
        .collect()
}

pub(super) fn circle(center: (f64, f64), r: f64) -> Vec<(f64, f64)> {
    ellipse(center, [r * r, 0.0, r * r], 1.0)
}

/// The part of the convex polygon `points` (either orientation) inside the box `b`
/// (Sutherland-Hodgman: cut by each side's half-plane in turn); empty when none is.
pub(super) fn clip_polygon(points: &[(f64, f64)], b: &Bounds) -> Vec<(f64, f64)> {
    let coord = |p: (f64, f64), axis: usize| if axis == 0 { p.0 } else { p.1 };
    let mut out = points.to_vec();
    // Each side: its axis (0: x, 1: y), where it lies, and whether the box is above it.
    for (axis, at, above) in [(0, b.x.0, true), (0, b.x.1, false), (1, b.y.0, true), (1, b.y.1, false)] {
        let inside = |p: (f64, f64)| if above { coord(p, axis) >= at } else { coord(p, axis) <= at };
        // Where the segment p q crosses the side (p and q on either side of it).
        let cross = |p: (f64, f64), q: (f64, f64)| {
            let t = (at - coord(p, axis)) / (coord(q, axis) - coord(p, axis));
            let c = (p.0 + t * (q.0 - p.0), p.1 + t * (q.1 - p.1));
            if axis == 0 { (at, c.1) } else { (c.0, at) }
        };
        let input = std::mem::take(&mut out);
        for (i, &q) in input.iter().enumerate() {
            let p = input[(i + input.len() - 1) % input.len()];
            match (inside(p), inside(q)) {
                (true, true) => out.push(q),
                (true, false) => out.push(cross(p, q)),
                (false, true) => out.extend([cross(p, q), q]),
                (false, false) => {}
            }
        }
    }
    out
}

/// The part of the segment `p q` inside the box `b` (Liang-Barsky), if any.
pub(super) fn clip_segment(p: (f64, f64), q: (f64, f64), b: &Bounds) -> Option<[(f64, f64); 2]> {
    let (dx, dy) = (q.0 - p.0, q.1 - p.1);
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for (num, den) in [(p.0 - b.x.0, -dx), (b.x.1 - p.0, dx), (p.1 - b.y.0, -dy), (b.y.1 - p.1, dy)] {
        if den == 0.0 {
            if num < 0.0 {
                return None;
            }
        } else if den < 0.0 {
            t0 = t0.max(num / den);
        } else {
            t1 = t1.min(num / den);
        }
    }
    (t0 <= t1).then_some([(p.0 + t0 * dx, p.1 + t0 * dy), (p.0 + t1 * dx, p.1 + t1 * dy)])
}

/// An axis-aligned box in data coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Bounds {
    pub(super) x: (f64, f64),
    pub(super) y: (f64, f64),
}

impl Bounds {
    /// The smallest box holding every finite point, or None if there is none.
    pub(super) fn of(points: impl IntoIterator<Item = (f64, f64)>) -> Option<Bounds> {
        points.into_iter().filter(|p| p.0.is_finite() && p.1.is_finite()).fold(None, |b, (x, y)| {
            let Some(b) = b else { return Some(Bounds { x: (x, x), y: (y, y) }) };
            Some(Bounds { x: (b.x.0.min(x), b.x.1.max(x)), y: (b.y.0.min(y), b.y.1.max(y)) })
        })
    }

    /// Grows each side by `frac` of the span, and a zero span to one of 2.
    pub(super) fn padded(self, frac: f64) -> Bounds {
        let pad = |(lo, hi): (f64, f64)| {
            if hi - lo > 1e-9 {
                let d = frac * (hi - lo);
                (lo - d, hi + d)
            } else {
                (lo - 1.0, hi + 1.0)
            }
        };
        Bounds { x: pad(self.x), y: pad(self.y) }
    }

    /// Grows the box about its centre so that one metre spans as many pixels along x as along y
    /// in a plotting area of `px` pixels.
    pub(super) fn with_equal_aspect(self, px: (u32, u32)) -> Bounds {
        let (w, h) = (f64::from(px.0.max(1)), f64::from(px.1.max(1)));
        let per_px = ((self.x.1 - self.x.0) / w).max((self.y.1 - self.y.0) / h);
        let around = |(lo, hi): (f64, f64), n: f64| {
            let c = 0.5 * (lo + hi);
            (c - 0.5 * per_px * n, c + 0.5 * per_px * n)
        };
        Bounds { x: around(self.x, w), y: around(self.y, h) }
    }
}

// ---------------------------------------------------------------------------------------------
// Figures
// ---------------------------------------------------------------------------------------------

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Dash {
    Solid,
    Dashed,
    Dotted,
}

/// A polyline, with a legend entry when labelled; a labelled series without points is a legend
/// entry only.
pub(super) struct Series {
    pub(super) label: Option<String>,
    pub(super) color: RGBAColor,
    pub(super) width: u32,
    pub(super) dash: Dash,
    pub(super) points: Vec<(f64, f64)>,
}

impl Series {
    pub(super) fn new(color: impl Color, width: u32, dash: Dash, points: Vec<(f64, f64)>) -> Series {
        let points = points.into_iter().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        Series { label: None, color: color.to_rgba(), width, dash, points }
    }

    pub(super) fn label(mut self, label: impl Into<String>) -> Series {
        self.label = Some(label.into());
        self
    }
}

/// A filled convex polygon in data coordinates (a piece of the static map), drawn over the grid
/// and under the series, cut at the chart's edges; of two points, a segment drawn as a line.
pub(super) struct Area {
    /// Its corners (or a segment's two ends), in data coordinates (m).
    pub(super) points: Vec<(f64, f64)>,
    pub(super) fill: RGBAColor,
    /// The colour of its 1 px outline, and of a segment's 2 px line.
    pub(super) edge: RGBAColor,
}

/// A filled dot of `radius` pixels (or another [`Shape`]).
pub(super) struct Marker {
    pub(super) pos: (f64, f64),
    pub(super) color: RGBAColor,
    pub(super) radius: i32,
    pub(super) shape: Shape,
}

/// How a marker is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Shape {
    /// A filled dot.
    Dot,
    /// A hollow square: where a path starts.
    Start,
    /// A hollow five-pointed star: the main robot's goal.
    Goal,
}

impl Marker {
    pub(super) fn dot(pos: (f64, f64), color: impl Color, radius: i32) -> Marker {
        Marker { pos, color: color.to_rgba(), radius, shape: Shape::Dot }
    }
}

/// A legend entry's sample: a line, points, or a marker.
#[derive(Debug, Clone, Copy)]
pub(super) enum Glyph {
    Line {
        color: RGBAColor,
        width: u32,
        dash: Dash,
    },
    Points(RGBAColor),
    Marker(Shape, RGBAColor),
    /// A filled, outlined square: an [`Area`]'s fill and edge.
    Area {
        fill: RGBAColor,
        edge: RGBAColor,
    },
}

/// Width of the legend panel to the right of every chart, pixels: the legend never covers data.
pub(super) const LEGEND_WIDTH: u32 = 300;
/// Height of one legend row, pixels.
pub(super) const LEGEND_ROW: i32 = 22;

/// A chart of polylines and dots in data coordinates, with a title, axis descriptions and legend.
pub(super) struct Figure {
    pub(super) title: &'static str,
    pub(super) x_desc: &'static str,
    pub(super) y_desc: &'static str,
    pub(super) size: (u32, u32),
    /// Same scale on both axes (for maps); otherwise the y axis starts at zero or below.
    pub(super) equal_aspect: bool,
    pub(super) series: Vec<Series>,
    pub(super) markers: Vec<Marker>,
    /// Filled areas under the series (the static map); none in most figures.
    pub(super) areas: Vec<Area>,
    /// Whether the axes' ranges hold the areas too (else only the series and markers, and the
    /// areas are cut at the chart's edges).
    pub(super) fit_areas: bool,
    /// Legend entries after the labelled series' own.
    pub(super) legend: Vec<(Glyph, String)>,
}

impl Figure {
    pub(super) fn bounds(&self, plot_px: (u32, u32)) -> Bounds {
        let areas = self.areas.iter().filter(|_| self.fit_areas).flat_map(|a| a.points.iter().copied());
        let points = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .chain(self.markers.iter().map(|m| m.pos))
            .chain(areas);
        let bounds = Bounds::of(points).unwrap_or(Bounds { x: (0.0, 1.0), y: (0.0, 1.0) });
        if self.equal_aspect {
            return bounds.padded(0.05).with_equal_aspect(plot_px);
        }
        // The x axis (time) spans the data exactly; the y axis starts at zero, or below if the
        // data do, with 5 % head room.
        let padded = bounds.padded(0.05);
        let x = if bounds.x.1 - bounds.x.0 > 1e-9 { bounds.x } else { padded.x };
        let lo = bounds.y.0.min(0.0);
        let hi = if bounds.y.1 - lo > 1e-9 { bounds.y.1 } else { lo + 1.0 };
        let pad = 0.05 * (hi - lo);
        Bounds { x, y: (if lo < 0.0 { lo - pad } else { 0.0 }, hi + pad) }
    }

    pub(super) fn draw(&self, path: &Path) -> Result<()> {
        let root = SVGBackend::new(path, (self.size.0 + LEGEND_WIDTH, self.size.1)).into_drawing_area();
        root.fill(&WHITE)?;
        let titled = root.titled(self.title, (FONT, TITLE_SIZE))?;
        let (area, legend_area) = titled.split_horizontally(self.size.0);
        // Building a chart draws nothing; the first one only measures the plotting area.
        let plot_px = chart_builder(&area).build_cartesian_2d(0.0..1.0, 0.0..1.0)?.plotting_area().dim_in_pixel();
        let b = self.bounds(plot_px);
        let mut chart = chart_builder(&area).build_cartesian_2d(b.x.0..b.x.1, b.y.0..b.y.1)?;
        chart
            .configure_mesh()
            .x_desc(self.x_desc)
            .y_desc(self.y_desc)
            .axis_desc_style((FONT, AXIS_DESC_SIZE))
            .label_style((FONT, LABEL_SIZE))
            .x_label_formatter(&tick_label)
            .y_label_formatter(&tick_label)
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()?;
        for a in &self.areas {
            if let [p, q] = a.points[..] {
                if let Some(ends) = clip_segment(p, q, &b) {
                    chart.draw_series(std::iter::once(PathElement::new(ends.to_vec(), a.edge.stroke_width(2))))?;
                }
                continue;
            }
            let mut inside = clip_polygon(&a.points, &b);
            if inside.len() < 3 {
                continue;
            }
            chart.draw_series(std::iter::once(Polygon::new(inside.clone(), a.fill.filled())))?;
            inside.push(inside[0]);
            chart.draw_series(std::iter::once(PathElement::new(inside, a.edge.stroke_width(1))))?;
        }
        let mut legend = Vec::new();
        for s in &self.series {
            let style = s.color.stroke_width(s.width);
            match s.dash.pattern() {
                None => chart.draw_series(LineSeries::new(s.points.iter().copied(), style))?,
                Some((on, off)) => {
                    chart.draw_series(DashedLineSeries::new(s.points.iter().copied(), on, off, style))?
                }
            };
            if let Some(label) = &s.label {
                legend.push((Glyph::Line { color: s.color, width: s.width, dash: s.dash }, label.clone()));
            }
        }
        for m in &self.markers {
            chart.plotting_area().draw(&(EmptyElement::at(m.pos) + marker_element(m.shape, m.radius, m.color)))?;
        }
        legend.extend(self.legend.iter().cloned());
        draw_legend(&legend_area, &legend)?;
        root.present()?;
        Ok(())
    }
}

/// A marker as pixel offsets around its anchor.
pub(super) fn marker_element<DB: DrawingBackend>(
    shape: Shape,
    r: i32,
    color: RGBAColor,
) -> DynElement<'static, DB, (i32, i32)> {
    match shape {
        Shape::Dot => Circle::new((0, 0), r, color.filled()).into_dyn(),
        Shape::Start => Rectangle::new([(-r, -r), (r, r)], color.stroke_width(2)).into_dyn(),
        Shape::Goal => {
            let pts: Vec<(i32, i32)> = (0..=10)
                .map(|i| {
                    let a = -std::f64::consts::FRAC_PI_2 + f64::from(i) * std::f64::consts::PI / 5.0;
                    let len = if i % 2 == 1 { 0.45 } else { 1.0 } * f64::from(r);
                    ((len * cos(a)).round() as i32, (len * sin(a)).round() as i32)
                })
                .collect();
            PathElement::new(pts, color.stroke_width(2)).into_dyn()
        }
    }
}

/// The legend, one row per entry, in the panel right of the chart (the rows that fit).
pub(super) fn draw_legend<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, entries: &[(Glyph, String)]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let rows = ((area.dim_in_pixel().1 as i32 - 2 * MARGIN as i32) / LEGEND_ROW).max(1) as usize;
    // What does not fit is said, not dropped silently.
    let more = entries.len().saturating_sub(rows);
    let shown = if more > 0 { rows - 1 } else { rows };
    if more > 0 {
        let y = MARGIN as i32 + LEGEND_ROW * shown as i32 + LEGEND_ROW / 2;
        let text = format!("... and {} more", more + 1);
        area.draw(&Text::new(text, (44, y - 8), (FONT, LABEL_SIZE).into_font().color(&LEGEND_COLOR)))?;
    }
    for (i, (glyph, label)) in entries.iter().take(shown).enumerate() {
        let y = MARGIN as i32 + LEGEND_ROW * i as i32 + LEGEND_ROW / 2;
        let (x0, x1) = (8, 36);
        match *glyph {
            Glyph::Line { color, width, dash } => {
                let style = color.stroke_width(width);
                let ends = vec![(x0, y), (x1, y)];
                match dash.pattern() {
                    None => area.draw(&PathElement::new(ends, style))?,
                    Some((on, off)) => area.draw(&DashedPathElement::new(ends, on, off, style))?,
                }
            }
            Glyph::Points(color) => {
                for dx in [10, 17, 24, 31] {
                    area.draw(&Circle::new((dx, y + if dx % 2 == 0 { -2 } else { 2 }), 2, color.filled()))?;
                }
            }
            Glyph::Marker(shape, color) => {
                let r = if shape == Shape::Dot { 4 } else { 6 };
                area.draw(&(EmptyElement::at(((x0 + x1) / 2, y)) + marker_element(shape, r, color)))?;
            }
            Glyph::Area { fill, edge } => {
                let corners = [(x0 + 4, y - 6), (x1 - 4, y + 6)];
                area.draw(&Rectangle::new(corners, fill.filled()))?;
                area.draw(&Rectangle::new(corners, edge.stroke_width(1)))?;
            }
        }
        area.draw(&Text::new(label.clone(), (x1 + 8, y - 8), (FONT, LABEL_SIZE).into_font().color(&LEGEND_COLOR)))?;
    }
    Ok(())
}

impl Dash {
    /// (dash, gap) lengths in pixels, or None for a solid line.
    pub(super) fn pattern(self) -> Option<(u32, u32)> {
        match self {
            Dash::Solid => None,
            Dash::Dashed => Some((8, 5)),
            Dash::Dotted => Some((2, 4)),
        }
    }
}

/// A tick value with at most three decimals and no trailing zeros: "20", "2.5", "-0.125".
pub(super) fn tick_label(v: &f64) -> String {
    if v.abs() < 5e-4 {
        return "0".into();
    }
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

pub(super) fn chart_builder<'a, 'b, DB: DrawingBackend>(area: &'a DrawingArea<DB, Shift>) -> ChartBuilder<'a, 'b, DB> {
    let mut builder = ChartBuilder::on(area);
    builder.margin(MARGIN).x_label_area_size(X_LABEL_AREA).y_label_area_size(Y_LABEL_AREA);
    builder
}

/// [`ROBOT_COLORS`]`[i]`, repeating.
pub(super) fn robot_color(i: usize) -> RGBColor {
    let hex = ROBOT_COLORS[i % ROBOT_COLORS.len()];
    let v = u32::from_str_radix(&hex[1..], 16).unwrap_or(0);
    RGBColor((v >> 16) as u8, (v >> 8) as u8, v as u8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipse_axes_follow_the_covariance() {
        // Variance 9 along x and 1 along y: the 2-sigma ellipse spans ±6 in x and ±2 in y.
        let pts = ellipse((1.0, -1.0), [9.0, 0.0, 1.0], 2.0);
        let b = Bounds::of(pts).unwrap();
        assert!((b.x.0 + 5.0).abs() < 1e-9 && (b.x.1 - 7.0).abs() < 1e-9, "{b:?}");
        assert!((b.y.0 + 3.0).abs() < 1e-2 && (b.y.1 - 1.0).abs() < 1e-2, "{b:?}");
        // Correlated: the major axis lies along the diagonal.
        let (l1, l2, angle) = cov_axes([2.0, 1.0, 2.0]);
        assert!((l1 - 3.0).abs() < 1e-12 && (l2 - 1.0).abs() < 1e-12);
        assert!((angle - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    }

    #[test]
    fn equal_aspect_keeps_the_box_and_matches_scales() {
        let b = Bounds { x: (0.0, 100.0), y: (-10.0, 10.0) }.with_equal_aspect((400, 300));
        let (sx, sy) = ((b.x.1 - b.x.0) / 400.0, (b.y.1 - b.y.0) / 300.0);
        assert!((sx - sy).abs() < 1e-12);
        assert_eq!(b.x, (0.0, 100.0));
        assert!(b.y.0 <= -10.0 && b.y.1 >= 10.0);
    }

    #[test]
    fn areas_are_cut_at_the_box() {
        let b = Bounds { x: (0.0, 10.0), y: (0.0, 10.0) };
        let inside = [(1.0, 1.0), (4.0, 1.0), (4.0, 4.0)];
        assert_eq!(clip_polygon(&inside, &b), inside, "inside: kept as it is");
        assert!(clip_polygon(&[(11.0, 1.0), (14.0, 1.0), (14.0, 4.0)], &b).is_empty(), "outside");
        // A wall across the box from x = -5 to 15, y 4..6: the box's width of it.
        let cut = clip_polygon(&[(-5.0, 4.0), (15.0, 4.0), (15.0, 6.0), (-5.0, 6.0)], &b);
        let area = |p: &[(f64, f64)]| {
            0.5 * (0..p.len()).map(|i| p[i].0 * p[(i + 1) % p.len()].1 - p[(i + 1) % p.len()].0 * p[i].1).sum::<f64>()
        };
        assert!((area(&cut) - 20.0).abs() < 1e-12, "{cut:?}");
        assert!(cut.iter().all(|p| (0.0..=10.0).contains(&p.0) && (4.0..=6.0).contains(&p.1)), "{cut:?}");
        // A triangle over a corner: the part inside is a pentagon, the 2 m square less a corner.
        let corner = clip_polygon(&[(8.0, 8.0), (11.0, 8.0), (8.0, 11.0)], &b);
        assert_eq!(corner.len(), 5, "{corner:?}");
        assert!((area(&corner) - 3.5).abs() < 1e-12, "{corner:?}");
        assert_eq!(clip_segment((-5.0, 5.0), (15.0, 5.0), &b), Some([(0.0, 5.0), (10.0, 5.0)]));
        assert_eq!(clip_segment((2.0, 2.0), (3.0, 3.0), &b), Some([(2.0, 2.0), (3.0, 3.0)]));
        assert_eq!(clip_segment((-5.0, 11.0), (15.0, 11.0), &b), None);
        assert_eq!(clip_segment((-5.0, 0.0), (5.0, 20.0), &b).map(|[p, q]| (p, q)), Some(((0.0, 10.0), (0.0, 10.0))));
    }

    #[test]
    fn tick_labels_drop_trailing_zeros() {
        let labels: Vec<_> = [0.0, -0.0, 1e-12, 20.0, 2.5, -0.125, 0.1 + 0.2, 1234.0].iter().map(tick_label).collect();
        assert_eq!(labels, ["0", "0", "0", "20", "2.5", "-0.125", "0.3", "1234"]);
    }

    #[test]
    fn line_chart_y_axis_starts_at_zero() {
        let series = vec![Series::new(BLACK, 1, Dash::Solid, vec![(0.0, 5.0), (2.0, 15.0)])];
        let fig = Figure {
            title: "t",
            x_desc: "x",
            y_desc: "y",
            size: LINE_CHART_SIZE,
            equal_aspect: false,
            series,
            markers: Vec::new(),
            areas: Vec::new(),
            fit_areas: false,
            legend: Vec::new(),
        };
        assert_eq!(fig.bounds((100, 100)), Bounds { x: (0.0, 2.0), y: (0.0, 15.75) });
    }
}
