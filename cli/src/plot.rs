//! PNG plots (training curves, evaluation figures) drawn with `plotters` on a bitmap, with an
//! embedded DejaVu Sans so that no system font is needed.

use std::path::Path;
use std::sync::Once;

use anyhow::{Context, Result};
use owas::figure::{Figure, Lane, Plot, ScatterGroup, Swatch};
use owas::train::EpochRecord;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle, FontTransform, HSLColor};

static FONT: Once = Once::new();
const DEJAVU: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");

/// Registers the embedded font under "sans-serif" (idempotent).
pub fn ensure_font() {
    FONT.call_once(|| {
        // The font is compiled in and known to parse; a failure here only loses text.
        let _ = register_font("sans-serif", FontStyle::Normal, DEJAVU);
        let _ = register_font("sans-serif", FontStyle::Bold, DEJAVU);
    });
}

/// A plotting error, naming the file.
pub fn err(path: &Path, e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("plotting {}: {e}", path.display())
}

/// One named line.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// One chart of several lines.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// A palette colour for series `i`.
pub fn colour(i: usize) -> RGBColor {
    const P: [RGBColor; 10] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    P[i % P.len()]
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// Draws `panels` side by side into a PNG at `path`.
pub fn line_panels(path: &Path, panels: &[Panel]) -> Result<()> {
    ensure_font();
    let w = 640 * panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (w, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let (x0, x1) = range(
            panel
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.0)),
        );
        let (y0, y1) = range(
            panel
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.1)),
        );
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| err(path, e))?;
        chart
            .configure_mesh()
            .x_desc(&panel.x_label)
            .y_desc(&panel.y_label)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| err(path, e))?;
        for (i, s) in panel.series.iter().enumerate() {
            let c = colour(i);
            chart
                .draw_series(LineSeries::new(s.points.iter().copied(), c.stroke_width(2)))
                .map_err(|e| err(path, e))?
                .label(&s.name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| err(path, e))?;
    }
    root.present().map_err(|e| err(path, e))?;
    Ok(())
}

/// A distinct colour for class `i` of many: the palette for the first ten, then hues spaced by
/// the golden angle so that neighbours stay apart however many classes there are.
pub fn class_colour(i: usize) -> RGBColor {
    if i < 10 {
        return colour(i);
    }
    let h = ((i - 10) as f64 * 0.618_033_988_75 + 0.07).fract();
    let l = if (i / 3).is_multiple_of(2) {
        0.45
    } else {
        0.62
    };
    let (r, g, b) = HSLColor(h, 0.65, l).to_backend_color().rgb;
    RGBColor(r, g, b)
}

/// The palette colour of a swatch.
pub fn swatch(s: Swatch) -> RGBColor {
    match s {
        Swatch::Class(i) => class_colour(i),
        Swatch::Grey(g) => RGBColor(g, g, g),
    }
}

/// Draws `plot` as a PNG at `path`, creating its folder.
pub fn draw(path: &Path, plot: &Plot) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    match plot {
        Plot::Confusion {
            title,
            rows,
            cols,
            counts,
        } => confusion_matrix(path, title, rows, cols, counts),
        Plot::Histograms {
            title,
            x_label,
            groups,
            marker,
            bins,
        } => histograms(path, title, x_label, groups, marker.clone(), *bins),
        Plot::Scatter { title, groups } => scatter(path, title, groups),
        Plot::Timeline {
            title,
            lanes,
            names,
            colours,
        } => timeline(path, title, lanes, names, colours),
    }
}

/// Draws each figure at its path under `dir`.
pub fn draw_all(dir: &Path, figures: &[Figure]) -> Result<()> {
    figures
        .iter()
        .try_for_each(|f| draw(&dir.join(&f.path), &f.plot))
}

/// Loss and accuracy curves of a training run as a PNG.
pub fn training_curves(path: &Path, history: &[EpochRecord]) -> Result<()> {
    let s = |name: &str, f: &dyn Fn(&EpochRecord) -> f64| Series {
        name: name.into(),
        points: history.iter().map(|r| (r.epoch as f64, f(r))).collect(),
    };
    line_panels(
        path,
        &[
            Panel {
                title: "loss".into(),
                x_label: "epoch".into(),
                y_label: "loss".into(),
                series: vec![
                    s("train (total)", &|r| r.train_loss),
                    s("train CE", &|r| r.train_ce),
                    s("val CE", &|r| r.val_loss),
                ],
            },
            Panel {
                title: "frame accuracy".into(),
                x_label: "epoch".into(),
                y_label: "%".into(),
                series: vec![
                    s("train", &|r| 100.0 * r.train_acc),
                    s("val", &|r| 100.0 * r.val_acc),
                ],
            },
        ],
    )
}

/// Colour of a count share `v` in 0..=1 (white to dark blue).
fn heat(v: f64) -> RGBColor {
    let v = v.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64| (a + (b - a) * v).round() as u8;
    RGBColor(lerp(255.0, 8.0), lerp(255.0, 48.0), lerp(255.0, 107.0))
}

/// A confusion matrix as a PNG: one row per truth class, one column per prediction, cells
/// shaded by the row share and labelled with the count. Drawn on the pixel area directly
/// because category axes with rotated labels are simpler that way than through a chart.
pub fn confusion_matrix(
    path: &Path,
    title: &str,
    rows: &[String],
    cols: &[String],
    counts: &[Vec<u64>],
) -> Result<()> {
    ensure_font();
    let (nr, nc) = (rows.len().max(1), cols.len().max(1));
    let cell: i32 = if nr.max(nc) > 20 { 22 } else { 36 };
    let (left, top) = (190i32, 60i32);
    let bottom = 170i32;
    let w = (left + cell * nc as i32 + 40) as u32;
    let h = (top + cell * nr as i32 + bottom) as u32;
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let font = |s: u32| ("sans-serif", s).into_font();
    root.draw(&Text::new(title.to_string(), (10, 15), font(20)))
        .map_err(|e| err(path, e))?;
    let small = if cell < 30 { 9 } else { 12 };
    for (r, name) in rows.iter().enumerate() {
        let total: u64 = counts.get(r).map(|c| c.iter().sum()).unwrap_or(0);
        let y = top + r as i32 * cell;
        let style = font(13)
            .color(&BLACK)
            .pos(Pos::new(HPos::Right, VPos::Center));
        root.draw(&Text::new(name.clone(), (left - 6, y + cell / 2), style))
            .map_err(|e| err(path, e))?;
        for c in 0..cols.len() {
            let n = counts
                .get(r)
                .and_then(|row| row.get(c))
                .copied()
                .unwrap_or(0);
            let share = if total > 0 {
                n as f64 / total as f64
            } else {
                0.0
            };
            let x = left + c as i32 * cell;
            root.draw(&Rectangle::new(
                [(x, y), (x + cell, y + cell)],
                heat(share).filled(),
            ))
            .map_err(|e| err(path, e))?;
            root.draw(&Rectangle::new(
                [(x, y), (x + cell, y + cell)],
                RGBColor(200, 200, 200).stroke_width(1),
            ))
            .map_err(|e| err(path, e))?;
            if n > 0 {
                let ink = if share > 0.5 { WHITE } else { BLACK };
                let style = font(small)
                    .color(&ink)
                    .pos(Pos::new(HPos::Center, VPos::Center));
                root.draw(&Text::new(
                    n.to_string(),
                    (x + cell / 2, y + cell / 2),
                    style,
                ))
                .map_err(|e| err(path, e))?;
            }
        }
    }
    let y0 = top + nr as i32 * cell + 6;
    for (c, name) in cols.iter().enumerate() {
        let x = left + c as i32 * cell + cell / 2;
        let style = font(13)
            .color(&BLACK)
            .transform(FontTransform::Rotate90)
            .pos(Pos::new(HPos::Left, VPos::Center));
        root.draw(&Text::new(name.clone(), (x, y0), style))
            .map_err(|e| err(path, e))?;
    }
    let style = font(14).color(&BLACK);
    root.draw(&Text::new(
        "rows: truth, columns: prediction".to_string(),
        (10, 38),
        style,
    ))
    .map_err(|e| err(path, e))?;
    root.present().map_err(|e| err(path, e))?;
    Ok(())
}

/// A 2-D scatter plot of labelled groups (used for the t-SNE of the features).
pub fn scatter(path: &Path, title: &str, groups: &[ScatterGroup]) -> Result<()> {
    ensure_font();
    let root = BitMapBackend::new(path, (1000, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let (x0, x1) = range(groups.iter().flat_map(|g| g.points.iter().map(|p| p.0)));
    let (y0, y1) = range(groups.iter().flat_map(|g| g.points.iter().map(|p| p.1)));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(path, e))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| err(path, e))?;
    // Known classes first, highlighted groups on top.
    let mut order: Vec<&ScatterGroup> = groups.iter().filter(|g| !g.highlight).collect();
    order.extend(groups.iter().filter(|g| g.highlight));
    for g in order {
        let c = swatch(g.colour);
        if g.highlight {
            chart
                .draw_series(
                    g.points
                        .iter()
                        .map(|&p| TriangleMarker::new(p, 5, c.filled())),
                )
                .map_err(|e| err(path, e))?
                .label(&g.name)
                .legend(move |(x, y)| TriangleMarker::new((x + 8, y), 5, c.filled()));
        } else {
            chart
                .draw_series(
                    g.points
                        .iter()
                        .map(|&p| Circle::new(p, 2, c.mix(0.7).filled())),
                )
                .map_err(|e| err(path, e))?
                .label(&g.name)
                .legend(move |(x, y)| Circle::new((x + 8, y), 4, c.filled()));
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(|e| err(path, e))?;
    root.present().map_err(|e| err(path, e))?;
    Ok(())
}

/// Overlaid normalised histograms (as step lines) of several groups of values on shared
/// bins, with an optional vertical marker (e.g. the novelty threshold).
pub fn histograms(
    path: &Path,
    title: &str,
    x_label: &str,
    groups: &[(String, Vec<f32>)],
    marker: Option<(String, f64)>,
    bins: usize,
) -> Result<()> {
    ensure_font();
    let bins = bins.max(1);
    let (lo, hi) = range(
        groups
            .iter()
            .flat_map(|g| g.1.iter().map(|&v| v as f64))
            .chain(marker.iter().map(|m| m.1)),
    );
    let width = (hi - lo) / bins as f64;
    let mut panel = Panel {
        title: title.to_string(),
        x_label: x_label.to_string(),
        y_label: "fraction of frames".to_string(),
        series: Vec::new(),
    };
    for (name, vals) in groups {
        let finite: Vec<f64> = vals
            .iter()
            .map(|&v| v as f64)
            .filter(|v| v.is_finite())
            .collect();
        if finite.is_empty() {
            continue;
        }
        let mut h = vec![0usize; bins];
        for v in &finite {
            let b = (((v - lo) / width) as usize).min(bins - 1);
            h[b] += 1;
        }
        let n = finite.len() as f64;
        let mut pts = Vec::with_capacity(2 * bins + 2);
        pts.push((lo, 0.0));
        for (i, &c) in h.iter().enumerate() {
            let y = c as f64 / n;
            pts.push((lo + i as f64 * width, y));
            pts.push((lo + (i + 1) as f64 * width, y));
        }
        pts.push((hi, 0.0));
        panel.series.push(Series {
            name: format!("{name} (n = {})", finite.len()),
            points: pts,
        });
    }
    if let Some((name, x)) = marker {
        let top = panel
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1))
            .fold(0.0f64, f64::max);
        panel.series.push(Series {
            name,
            points: vec![(x, 0.0), (x, top.max(1e-3))],
        });
    }
    line_panels(path, &[panel])
}

/// Label timelines (e.g. truth above prediction) as coloured runs, with a legend of the
/// labels that occur; `names[i]` and `colours[i]` describe label `i`.
pub fn timeline(
    path: &Path,
    title: &str,
    lanes: &[Lane],
    names: &[String],
    colours: &[Swatch],
) -> Result<()> {
    ensure_font();
    let len = lanes.iter().map(Lane::len).max().unwrap_or(0).max(1);
    let mut used: Vec<usize> = lanes
        .iter()
        .flat_map(|l| l.runs.iter().filter_map(|r| r.0))
        .collect();
    used.sort_unstable();
    used.dedup();
    let (left, top, lane_h, gap) = (110i32, 40i32, 40i32, 12i32);
    let plot_w = 1200i32;
    let legend_cols = 4usize;
    let legend_rows = used.len().div_ceil(legend_cols) as i32;
    let h = top + lanes.len() as i32 * (lane_h + gap) + 30 + legend_rows * 20 + 10;
    let root =
        BitMapBackend::new(path, ((left + plot_w + 20) as u32, h as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let font = |s: u32| ("sans-serif", s).into_font();
    root.draw(&Text::new(title.to_string(), (10, 10), font(18)))
        .map_err(|e| err(path, e))?;
    let x_of = |i: usize| left + (i as f64 * plot_w as f64 / len as f64).round() as i32;
    for (k, lane) in lanes.iter().enumerate() {
        let y = top + k as i32 * (lane_h + gap);
        let style = font(14)
            .color(&BLACK)
            .pos(Pos::new(HPos::Right, VPos::Center));
        root.draw(&Text::new(
            lane.name.clone(),
            (left - 8, y + lane_h / 2),
            style,
        ))
        .map_err(|e| err(path, e))?;
        let mut i = 0;
        for &(label, n) in &lane.runs {
            if let Some(l) = label {
                let c = colours.get(l).copied().map_or(BLACK, swatch);
                root.draw(&Rectangle::new(
                    [(x_of(i), y), (x_of(i + n), y + lane_h)],
                    c.filled(),
                ))
                .map_err(|e| err(path, e))?;
            }
            i += n;
        }
        root.draw(&Rectangle::new(
            [(left, y), (left + plot_w, y + lane_h)],
            BLACK.stroke_width(1),
        ))
        .map_err(|e| err(path, e))?;
    }
    let ly = top + lanes.len() as i32 * (lane_h + gap);
    root.draw(&Text::new(
        format!("{len} frames"),
        (left, ly),
        font(12).color(&BLACK),
    ))
    .map_err(|e| err(path, e))?;
    for (n, &l) in used.iter().enumerate() {
        let x = left + (n % legend_cols) as i32 * (plot_w / legend_cols as i32);
        let y = ly + 20 + (n / legend_cols) as i32 * 20;
        let c = colours.get(l).copied().map_or(BLACK, swatch);
        root.draw(&Rectangle::new([(x, y), (x + 14, y + 14)], c.filled()))
            .map_err(|e| err(path, e))?;
        let name = names.get(l).cloned().unwrap_or_else(|| l.to_string());
        root.draw(&Text::new(name, (x + 20, y), font(12).color(&BLACK)))
            .map_err(|e| err(path, e))?;
    }
    root.present().map_err(|e| err(path, e))?;
    Ok(())
}
