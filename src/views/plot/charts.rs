//! The experiments' charts: interval lines (sweeps), the scale figure, the
//! reliability diagram (calibration), heat maps and band curves (the study).

use super::*;
use swarm_common::math::{log2, log10};

/// One line of an interval figure: its label and, per x value (as given on the command line),
/// the estimate there with its 95 % interval `(value, low, high)` (NaN bounds: no interval).
pub type IntervalSeries = (String, Vec<(String, (f64, f64, f64))>);

/// A small SVG (as text, for inlining in a page): `title` against `x_desc`, each series' means
/// joined by a line, with error bars of their 95 % intervals. The x values are placed by value when
/// every one is a number, otherwise in first-seen order as categories. The y axis spans the data
/// (151.4 against 151.5 m must not look flat), and the lines are set a little apart along x, so
/// lines with equal values stay visible side by side.
pub fn interval_svg(title: &str, x_desc: &str, series: &[IntervalSeries]) -> Result<String> {
    register_font()?;
    let mut xs: Vec<&str> = Vec::new();
    for (_, pts) in series {
        for (x, _) in pts {
            if !xs.contains(&x.as_str()) {
                xs.push(x);
            }
        }
    }
    let numeric: Option<Vec<f64>> = xs.iter().map(|x| x.parse::<f64>().ok().filter(|v| v.is_finite())).collect();
    let place = |x: &str| -> f64 {
        match &numeric {
            Some(_) => x.parse().unwrap_or(f64::NAN),
            None => xs.iter().position(|v| *v == x).map_or(f64::NAN, |i| i as f64),
        }
    };
    let finite = |v: &f64| v.is_finite();
    let all_x: Vec<f64> = xs.iter().map(|x| place(x)).filter(finite).collect();
    let (x0, x1) = all_x.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let (x0, x1) = if x0.is_finite() && x1 > x0 { (x0, x1) } else { (x0.min(0.0) - 0.5, x1.max(0.0) + 0.5) };
    let pad = 0.06 * (x1 - x0);
    let ys: Vec<f64> =
        series.iter().flat_map(|(_, p)| p.iter().flat_map(|(_, (m, lo, hi))| [*m, *lo, *hi])).filter(finite).collect();
    let (ylo, y1) = ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let (ylo, y1) = match (ylo.is_finite(), y1 > ylo) {
        (false, _) => (0.0, 1.0),
        // Padded, but never below 0 for data that cannot be (rates, lengths, times).
        (true, true) => {
            ((ylo - 0.08 * (y1 - ylo)).max(if ylo >= 0.0 { 0.0 } else { f64::NEG_INFINITY }), y1 + 0.08 * (y1 - ylo))
        }
        // One value: a span around it.
        (true, false) => (ylo - 0.5 * ylo.abs().max(1e-3), ylo + 0.5 * ylo.abs().max(1e-3)),
    };
    // Line i of n sits (i - (n - 1) / 2) * 1.5 % of the x range off its value (less for many lines).
    let step = 0.015f64.min(0.1 / series.len().max(1) as f64);
    let dodge = |i: usize| (i as f64 - (series.len() as f64 - 1.0) / 2.0) * step * (x1 - x0 + 2.0 * pad);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (520, 360)).into_drawing_area();
        root.fill(&WHITE)?;
        let titled = root.titled(title, (FONT, 18.0))?;
        // The legend below the chart: a row per line (at most 6).
        let legend_px = 2 * MARGIN + LEGEND_ROW as u32 * series.len().clamp(1, 6) as u32;
        let (area, legend_area) = titled.split_vertically(titled.dim_in_pixel().1.saturating_sub(legend_px));
        let mut chart = ChartBuilder::on(&area)
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d((x0 - pad)..(x1 + pad), ylo..y1)?;
        let labels = xs.clone();
        let categorical = numeric.is_none();
        let x_label = move |v: &f64| {
            if categorical {
                let i = v.round();
                if (v - i).abs() < 1e-9 && i >= 0.0 {
                    labels.get(i as usize).map_or(String::new(), |s| s.to_string())
                } else {
                    String::new()
                }
            } else {
                tick_label(v)
            }
        };
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .axis_desc_style((FONT, 14.0))
            .label_style((FONT, 12.0))
            .x_label_formatter(&x_label)
            .y_label_formatter(&tick_label)
            .x_labels(if categorical { xs.len().max(2) * 4 + 1 } else { 8 })
            .light_line_style(RGBColor(238, 238, 238))
            .draw()?;
        let mut legend = Vec::new();
        for (i, (label, pts)) in series.iter().enumerate() {
            let color = robot_color(i);
            let mut p: Vec<(f64, f64, f64, f64)> = pts
                .iter()
                .map(|(x, (m, lo, hi))| (place(x) + dodge(i), *m, *lo, *hi))
                .filter(|(x, m, _, _)| x.is_finite() && m.is_finite())
                .collect();
            p.sort_by(|a, b| a.0.total_cmp(&b.0));
            chart.draw_series(LineSeries::new(p.iter().map(|&(x, m, _, _)| (x, m)), color.stroke_width(2)))?;
            // Error bars: the interval, with caps 2 % of the axis wide.
            let cap = 0.01 * (x1 - x0 + 2.0 * pad);
            for &(x, _, lo, hi) in p.iter().filter(|(_, _, lo, hi)| lo.is_finite() && hi.is_finite()) {
                for seg in
                    [vec![(x, lo), (x, hi)], vec![(x - cap, lo), (x + cap, lo)], vec![(x - cap, hi), (x + cap, hi)]]
                {
                    chart.plotting_area().draw(&PathElement::new(seg, color.stroke_width(1)))?;
                }
            }
            chart.draw_series(p.iter().map(|&(x, m, _, _)| Circle::new((x, m), 3, color.filled())))?;
            legend.push((Glyph::Line { color: color.to_rgba(), width: 2, dash: Dash::Solid }, label.clone()));
        }
        draw_legend(&legend_area, &legend)?;
        root.present()?;
    }
    Ok(svg)
}

/// One mode's line of the scale figure: its name, (size, median step us) and fitted exponent.
pub type ScaleSeries<'a> = (&'a str, Vec<(usize, f64)>, Option<f64>);

/// The scale figure: median step wall time against the size (`axis`: `robots` or
/// `obstacles`), both on log scales (log2 of the size, log10 of the time in ms), one line per
/// mode, the fitted growth exponent in the legend.
pub fn write_scale_figure(series: &[ScaleSeries<'_>], axis: &str, path: &Path) -> Result<()> {
    let (title, x_desc, power) = match axis {
        "obstacles" => ("Step wall time against moving obstacles", "log2 obstacles", "K"),
        _ => ("Step wall time against swarm size", "log2 robots", "N"),
    };
    register_font()?;
    let lines = series
        .iter()
        .enumerate()
        .map(|(i, (mode, pts, exponent))| {
            let points = pts.iter().map(|(n, us)| (log2(*n as f64), log10(us / 1000.0))).collect();
            let label = match exponent {
                Some(e) => format!("{mode}: ~ {power}^{e:.2}"),
                None => (*mode).to_string(),
            };
            Series::new(robot_color(i), 2, Dash::Solid, points).label(label)
        })
        .collect();
    let markers = series
        .iter()
        .enumerate()
        .flat_map(|(i, (_, pts, _))| {
            pts.iter().map(move |(n, us)| Marker::dot((log2(*n as f64), log10(us / 1000.0)), robot_color(i), 3))
        })
        .collect();
    Figure {
        title,
        x_desc,
        y_desc: "log10 median step wall time (ms)",
        size: LINE_CHART_SIZE,
        equal_aspect: false,
        series: lines,
        markers,
        areas: Vec::new(),
        fit_areas: false,
        legend: Vec::new(),
    }
    .draw(path)
}

/// One scenario's reliability points: (requested risk, measured rate, its
/// Wilson interval's low and high end).
pub type ReliabilitySeries<'a> = (&'a str, Vec<(f64, f64, f64, f64)>);

/// The reliability diagram: measured violation rate against requested risk,
/// one line per scenario with its 95 % intervals as bars, and the diagonal
/// (a calibrated controller's points lie on or below it).
pub fn write_reliability_figure(series: &[ReliabilitySeries<'_>], path: &Path) -> Result<()> {
    register_font()?;
    let top = series.iter().flat_map(|(_, pts)| pts.iter().map(|p| p.0.max(p.3))).fold(0.05, f64::max) * 1.05;
    let mut lines = vec![
        Series::new(RGBColor(90, 90, 90), 1, Dash::Dashed, vec![(0.0, 0.0), (top, top)]).label("measured = requested"),
    ];
    let mut markers = Vec::new();
    for (i, (name, pts)) in series.iter().enumerate() {
        let color = robot_color(i);
        lines.push(Series::new(color, 2, Dash::Solid, pts.iter().map(|p| (p.0, p.1)).collect()).label(*name));
        for &(req, rate, lo, hi) in pts {
            lines.push(Series::new(color, 1, Dash::Solid, vec![(req, lo), (req, hi)]));
            markers.push(Marker::dot((req, rate), color, 3));
        }
    }
    Figure {
        title: "Chance constraint: measured against requested collision risk",
        x_desc: "requested risk per horizon (mpc.risk)",
        y_desc: "measured margin-violation rate per episode",
        size: LINE_CHART_SIZE,
        equal_aspect: false,
        series: lines,
        markers,
        areas: Vec::new(),
        fit_areas: false,
        legend: Vec::new(),
    }
    .draw(path)
}

/// One panel of a heat map: its title, the value of each cell (`values[delay][loss]`, NaN for
/// none), and how a value is printed in its cell.
pub struct HeatPanel<'a> {
    /// Panel title (the metric and its unit).
    pub title: &'a str,
    /// Values by row (y axis) then column (x axis).
    pub values: Vec<Vec<f64>>,
    /// Decimals printed in the cells.
    pub digits: usize,
}

/// A sequential colour (light yellow to dark blue) for `f` in 0..=1.
fn sequential(f: f64) -> RGBColor {
    const STOPS: [(f64, (f64, f64, f64)); 4] = [
        (0.0, (255.0, 255.0, 204.0)),
        (0.35, (161.0, 218.0, 180.0)),
        (0.7, (65.0, 182.0, 196.0)),
        (1.0, (37.0, 52.0, 148.0)),
    ];
    let f = if f.is_finite() { f.clamp(0.0, 1.0) } else { 0.0 };
    let i = STOPS.iter().position(|s| s.0 >= f).unwrap_or(STOPS.len() - 1).max(1);
    let ((a, ca), (b, cb)) = (STOPS[i - 1], STOPS[i]);
    let t = if b > a { (f - a) / (b - a) } else { 0.0 };
    let mix = |x: f64, y: f64| (x + t * (y - x)).round() as u8;
    RGBColor(mix(ca.0, cb.0), mix(ca.1, cb.1), mix(ca.2, cb.2))
}

/// Heat maps side by side over the same grid: x categories (`x_labels`), y categories
/// (`y_labels`), each cell coloured by its value within the panel's range and labelled with it.
pub fn write_heatmaps(
    title: &str,
    (x_desc, x_labels): (&str, &[String]),
    (y_desc, y_labels): (&str, &[String]),
    panels: &[HeatPanel<'_>],
    path: &Path,
) -> Result<()> {
    register_font()?;
    ensure!(!x_labels.is_empty() && !y_labels.is_empty(), "a heat map needs at least one cell");
    let width = 430 * panels.len().max(1) as u32;
    let root = SVGBackend::new(path, (width, 430)).into_drawing_area();
    root.fill(&WHITE)?;
    let area = root.titled(title, (FONT, 22.0))?;
    let (nx, ny) = (x_labels.len(), y_labels.len());
    for (panel, sub) in panels.iter().zip(area.split_evenly((1, panels.len().max(1)))) {
        let finite: Vec<f64> = panel.values.iter().flatten().copied().filter(|v| v.is_finite()).collect();
        let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mut chart = ChartBuilder::on(&sub)
            .caption(panel.title, (FONT, 17.0))
            .margin(MARGIN)
            .x_label_area_size(X_LABEL_AREA)
            .y_label_area_size(Y_LABEL_AREA)
            .build_cartesian_2d(0.0..nx as f64, 0.0..ny as f64)?;
        // Cell i spans [i, i + 1]; its label sits at the centre i + 0.5.
        let label = |labels: &[String], v: &f64| {
            let i = (v - 0.5).round();
            if (v - 0.5 - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .axis_desc_style((FONT, 15.0))
            .label_style((FONT, 14.0))
            .x_labels(2 * nx + 1)
            .y_labels(2 * ny + 1)
            .x_label_formatter(&|v| label(x_labels, v))
            .y_label_formatter(&|v| label(y_labels, v))
            .draw()?;
        for (j, row) in panel.values.iter().enumerate().take(ny) {
            for (i, &v) in row.iter().enumerate().take(nx) {
                let f = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
                let color = if v.is_finite() { sequential(f) } else { RGBColor(230, 230, 230) };
                let (x, y) = (i as f64, j as f64);
                chart.draw_series(std::iter::once(Rectangle::new([(x, y), (x + 1.0, y + 1.0)], color.filled())))?;
                let text = if v.is_finite() { format!("{v:.*}", panel.digits) } else { "-".into() };
                // Dark text on light cells, white on dark ones.
                let ink = if f > 0.6 && v.is_finite() { WHITE } else { BLACK };
                let centre = plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Center,
                );
                let style = TextStyle::from((FONT, 15.0).into_font()).color(&ink).pos(centre);
                chart.draw_series(std::iter::once(Text::new(text, (x + 0.5, y + 0.5), style)))?;
            }
        }
    }
    root.present()?;
    Ok(())
}

/// A line with its 95 % band: name, colour index, dashed or not, and (x, value, band low, band
/// high) points.
pub type BandSeries<'a> = (&'a str, usize, bool, Vec<(f64, f64, f64, f64)>);

/// Panels side by side, each a set of lines with shaded 95 % bands against the same x axis.
pub fn write_band_curves(title: &str, x_desc: &str, panels: &[(&str, Vec<BandSeries<'_>>)], path: &Path) -> Result<()> {
    register_font()?;
    let width = 430 * panels.len().max(1) as u32;
    let root = SVGBackend::new(path, (width, 430)).into_drawing_area();
    root.fill(&WHITE)?;
    let area = root.titled(title, (FONT, 22.0))?;
    for ((y_desc, series), sub) in panels.iter().zip(area.split_evenly((1, panels.len().max(1)))) {
        let pts = series.iter().flat_map(|s| s.3.iter().flat_map(|&(x, m, lo, hi)| [(x, m), (x, lo), (x, hi)]));
        let b = Bounds::of(pts).unwrap_or(Bounds { x: (0.0, 1.0), y: (0.0, 1.0) }).padded(0.05);
        let y0 = if b.y.0 > 0.0 && b.y.0 < 0.3 * b.y.1 { 0.0 } else { b.y.0 };
        let mut chart = chart_builder(&sub).build_cartesian_2d(b.x.0..b.x.1, y0..b.y.1)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(*y_desc)
            .axis_desc_style((FONT, 15.0))
            .label_style((FONT, 14.0))
            .x_label_formatter(&tick_label)
            .y_label_formatter(&tick_label)
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()?;
        for (name, color, dashed, points) in series {
            let c = robot_color(*color);
            let band: Vec<(f64, f64)> = points
                .iter()
                .map(|&(x, m, _, hi)| (x, if hi.is_finite() { hi } else { m }))
                .chain(points.iter().rev().map(|&(x, m, lo, _)| (x, if lo.is_finite() { lo } else { m })))
                .filter(|p| p.1.is_finite())
                .collect();
            if points.len() > 1 {
                chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.18).filled())))?;
            }
            let line: Vec<(f64, f64)> = points.iter().map(|&(x, m, _, _)| (x, m)).filter(|p| p.1.is_finite()).collect();
            let style = c.stroke_width(2);
            let anno = if *dashed {
                chart.draw_series(DashedLineSeries::new(line.clone(), 8, 5, style))?
            } else {
                chart.draw_series(LineSeries::new(line.clone(), style))?
            };
            let dash = *dashed;
            anno.label(*name).legend(move |(x, y)| {
                let ends = vec![(x, y), (x + 24, y)];
                if dash {
                    DashedPathElement::new(ends, 8, 5, style).into_dyn()
                } else {
                    PathElement::new(ends, style).into_dyn()
                }
            });
            chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font((FONT, 13.0))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interval_figures_span_their_data_and_keep_equal_lines_apart() {
        let line = |label: &str| -> IntervalSeries {
            let pts = [("0", 151.4), ("0.5", 151.5)].map(|(x, m)| (x.to_string(), (m, m - 0.02, m + 0.02)));
            (label.to_string(), pts.to_vec())
        };
        let svg = interval_svg("path length (m)", "comm.drop_probability", &[line("case3"), line("case4")]).unwrap();
        let doc = roxmltree::Document::parse(&svg).unwrap();
        // The y ticks lie around the data, not down to 0.
        let ticks: Vec<f64> = doc.descendants().filter_map(|n| n.text()?.trim().parse::<f64>().ok()).collect();
        let ys: Vec<f64> = ticks.iter().copied().filter(|v| *v > 1.0).collect();
        assert!(!ys.is_empty() && ys.iter().all(|y| (151.0..152.0).contains(y)), "{ticks:?}");
        // Two lines of equal values: their points side by side, four dots at four places.
        let mut cx: Vec<String> = doc
            .descendants()
            .filter(|n| n.has_tag_name("circle"))
            .filter_map(|n| n.attribute("cx").map(String::from))
            .collect();
        cx.sort();
        cx.dedup();
        assert_eq!(cx.len(), 4, "{cx:?}");
    }
}
