//! Data series and a moving-average smoother for noisy curves.

/// One named line on a chart.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// Legend label.
    pub name: String,
    /// `(x, y)` points, drawn in order; non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series from a name and its points.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points,
        }
    }

    /// A series from y values at x = 0, 1, 2, ... (e.g. a loss per step).
    pub fn from_values(name: impl Into<String>, values: &[f64]) -> Self {
        Self::new(
            name,
            values
                .iter()
                .enumerate()
                .map(|(i, &y)| (i as f64, y))
                .collect(),
        )
    }
}

/// Trailing moving average over the last `window` finite points.
///
/// Points with a non-finite coordinate are dropped first; each remaining point keeps its
/// x and gets the mean y of itself and up to `window - 1` preceding points, so the output
/// has one point per finite input point. `window` 0 or 1 returns the finite points as-is.
pub fn smooth(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let finite: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let window = window.max(1);
    let mut out = Vec::with_capacity(finite.len());
    let mut sum = 0.0;
    for (i, &(x, y)) in finite.iter().enumerate() {
        sum += y;
        if i >= window {
            sum -= finite[i - window].1;
        }
        let n = (i + 1).min(window);
        out.push((x, sum / n as f64));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trailing_average() {
        let pts: Vec<(f64, f64)> = (1..=5).map(|i| (i as f64, i as f64)).collect();
        let s = smooth(&pts, 3);
        let ys: Vec<f64> = s.iter().map(|p| p.1).collect();
        assert_eq!(ys, vec![1.0, 1.5, 2.0, 3.0, 4.0]);
        let xs: Vec<f64> = s.iter().map(|p| p.0).collect();
        assert_eq!(xs, vec![1.0, 2.0, 3.0, 4.0, 5.0]);
    }

    #[test]
    fn small_windows_and_non_finite_points() {
        let pts = vec![
            (0.0, 4.0),
            (1.0, f64::NAN),
            (f64::INFINITY, 1.0),
            (2.0, 2.0),
        ];
        assert_eq!(smooth(&pts, 0), vec![(0.0, 4.0), (2.0, 2.0)]);
        assert_eq!(smooth(&pts, 1), vec![(0.0, 4.0), (2.0, 2.0)]);
        assert_eq!(smooth(&pts, 10), vec![(0.0, 4.0), (2.0, 3.0)]);
        assert!(smooth(&[], 5).is_empty());
    }

    #[test]
    fn from_values_numbers_steps() {
        let s = Series::from_values("loss", &[3.0, 2.0]);
        assert_eq!(s.name, "loss");
        assert_eq!(s.points, vec![(0.0, 3.0), (1.0, 2.0)]);
    }
}
