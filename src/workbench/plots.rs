//! SVG plots for the report, drawn with plotters: training curves, precision–recall
//! curves, confusion matrices and embedding scatter plots.

use plotters::prelude::*;

/// Line series: (label, colour index, points).
pub type Series = (String, usize, Vec<(f64, f64)>);

const COLOURS: [RGBColor; 6] = [RGBColor(31, 119, 180), RGBColor(255, 127, 14), RGBColor(44, 160, 44), RGBColor(214, 39, 40), RGBColor(148, 103, 189), RGBColor(140, 86, 75)];

/// A line chart over [x0, x1] × [0, y1] as an SVG string.
pub fn lines(title: &str, x_label: &str, y_label: &str, x_range: (f64, f64), y_max: f64, series: &[Series]) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (520, 300)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(x_range.0..x_range.1, 0.0..y_max)
            .map_err(|e| e.to_string())?;
        chart.configure_mesh().x_desc(x_label).y_desc(y_label).draw().map_err(|e| e.to_string())?;
        for (label, colour, points) in series {
            let c = COLOURS[colour % COLOURS.len()];
            chart.draw_series(LineSeries::new(points.iter().copied(), c.stroke_width(2))).map_err(|e| e.to_string())?.label(label.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// A confusion-matrix heat map (rows: true class, columns: predicted) as an SVG string.
pub fn confusion(title: &str, matrix: &[Vec<usize>]) -> Result<String, String> {
    let k = matrix.len().max(1);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (340, 340)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let mut chart = ChartBuilder::on(&root).caption(title, ("sans-serif", 14)).margin(10).x_label_area_size(30).y_label_area_size(30).build_cartesian_2d(0..k, 0..k).map_err(|e| e.to_string())?;
        chart.configure_mesh().disable_mesh().x_desc("predicted").y_desc("true").draw().map_err(|e| e.to_string())?;
        for (t, row) in matrix.iter().enumerate() {
            let total = row.iter().sum::<usize>().max(1) as f64;
            for (p, &n) in row.iter().enumerate() {
                let v = n as f64 / total;
                let shade = RGBColor((255.0 * (1.0 - v)) as u8, (255.0 * (1.0 - 0.6 * v)) as u8, 255);
                chart.draw_series(std::iter::once(Rectangle::new([(p, k - 1 - t), (p + 1, k - t)], shade.filled()))).map_err(|e| e.to_string())?;
            }
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// A scatter plot of point groups (label, colour index, points), axes fitted to the
/// points with a 5 % margin, as an SVG string.
pub fn scatter(title: &str, x_label: &str, y_label: &str, groups: &[Series]) -> Result<String, String> {
    let all = || groups.iter().flat_map(|g| g.2.iter());
    let range = |f: fn(&(f64, f64)) -> f64| {
        let (lo, hi) = all().map(f).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        if !lo.is_finite() {
            return (-1.0, 1.0);
        }
        let pad = ((hi - lo) * 0.05).max(1e-6);
        (lo - pad, hi + pad)
    };
    let ((x0, x1), (y0, y1)) = (range(|p| p.0), range(|p| p.1));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (520, 380)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let mut chart = ChartBuilder::on(&root).caption(title, ("sans-serif", 16)).margin(10).x_label_area_size(35).y_label_area_size(45).build_cartesian_2d(x0..x1, y0..y1).map_err(|e| e.to_string())?;
        chart.configure_mesh().x_desc(x_label).y_desc(y_label).draw().map_err(|e| e.to_string())?;
        for (label, colour, points) in groups {
            let c = COLOURS[colour % COLOURS.len()];
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, c.mix(0.7).filled()))).map_err(|e| e.to_string())?.label(label.as_str()).legend(move |(x, y)| Circle::new((x + 8, y), 4, c.filled()));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}
