//! Value parsers for flags that size an allocation or a loop: a value out of range is refused
//! by clap with the flag's name, the value and the range, before anything runs.

/// A view side in pixels (`housesim::scene::MIN_VIEW_SIZE..=MAX_VIEW_SIZE`).
pub fn view_size(s: &str) -> Result<u32, String> {
    let v: u32 = s.parse().map_err(|e| format!("{s:?}: {e}"))?;
    housesim::scene::check_view_size(v, "the view size").map_err(|e| e.to_string())?;
    Ok(v)
}

/// A count in `1..=MAX_COUNT` (images, tokens, repeats, scenes, ...).
pub fn count(s: &str) -> Result<usize, String> {
    bounded(s, 1, MAX_COUNT)
}

/// A count in `0..=MAX_COUNT` (history lengths, optional extras).
pub fn count0(s: &str) -> Result<usize, String> {
    bounded(s, 0, MAX_COUNT)
}

/// Largest count accepted by [`count`] and [`count0`].
pub const MAX_COUNT: usize = 1 << 20;

fn bounded(s: &str, lo: usize, hi: usize) -> Result<usize, String> {
    let v: usize = s.parse().map_err(|e| format!("{s:?}: {e}"))?;
    if !(lo..=hi).contains(&v) {
        return Err(format!("{v} is out of range ({lo}..={hi})"));
    }
    Ok(v)
}

/// Largest step count accepted by [`steps`] (the trainer's `train.steps` bound).
pub const MAX_STEPS: usize = umcot::train::bounds::MAX_STEPS;

/// A number of optimiser steps or iterations in `1..=MAX_STEPS`.
pub fn steps(s: &str) -> Result<usize, String> {
    bounded(s, 1, MAX_STEPS)
}

/// A step period in `0..=MAX_STEPS` (0: off).
pub fn period(s: &str) -> Result<usize, String> {
    bounded(s, 0, MAX_STEPS)
}

/// A thread count in `1..=MAX_THREADS`.
pub fn threads(s: &str) -> Result<usize, String> {
    bounded(s, 1, MAX_THREADS)
}

/// Largest thread count accepted by [`threads`].
pub const MAX_THREADS: usize = 1024;

/// The side of a drawn image (a grid tile, a report view) in pixels, `16..=2048`.
pub fn tile_side(s: &str) -> Result<u32, String> {
    let v = bounded(s, 16, 2048)?;
    Ok(v as u32)
}

/// A finite number `>= 0` (a temperature, a loss weight, a time limit).
pub fn non_negative(s: &str) -> Result<f64, String> {
    real_in(s, 0.0, f64::MAX)
}

/// A finite number `> 0` (a timeout, a time limit).
pub fn positive(s: &str) -> Result<f64, String> {
    let v = real_in(s, 0.0, f64::MAX)?;
    if v == 0.0 {
        return Err("0 is out of range (a finite number > 0)".into());
    }
    Ok(v)
}

/// A number of attempts in `1..=MAX_ATTEMPTS`.
pub fn attempts(s: &str) -> Result<u32, String> {
    Ok(bounded(s, 1, MAX_ATTEMPTS as usize)? as u32)
}

/// Largest count accepted by [`attempts`].
pub const MAX_ATTEMPTS: u32 = 100;

/// A probability in `[0, 1]`.
pub fn probability(s: &str) -> Result<f64, String> {
    real_in(s, 0.0, 1.0)
}

/// A finite number (of either sign).
pub fn finite(s: &str) -> Result<f64, String> {
    real_in(s, f64::MIN, f64::MAX)
}

fn real_in(s: &str, lo: f64, hi: f64) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{s:?}: {e}"))?;
    if !(v.is_finite() && (lo..=hi).contains(&v)) {
        let range = match (lo == f64::MIN, hi == f64::MAX) {
            (true, _) => "a finite number".to_string(),
            (false, true) => format!("a finite number >= {lo}"),
            (false, false) => format!("a finite number in [{lo}, {hi}]"),
        };
        return Err(format!("{v} is out of range ({range})"));
    }
    Ok(v)
}

/// An image side for the model in pixels (`1..=umcot::navmodel::MAX_IMAGE_SIDE`).
pub fn image_side(s: &str) -> Result<usize, String> {
    bounded(s, 1, umcot::navmodel::MAX_IMAGE_SIDE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_values_are_refused_with_the_range() {
        assert_eq!(view_size("366"), Ok(366));
        assert!(view_size("100000").unwrap_err().contains("2048"));
        assert!(view_size("-1").is_err());
        assert!(count("0").unwrap_err().contains("out of range"));
        assert_eq!(count0("0"), Ok(0));
        assert!(image_side("100000").is_err());
        assert!(steps("1000000000000").unwrap_err().contains("100000000"));
        assert_eq!(period("0"), Ok(0));
        assert!(tile_side("1000000000").unwrap_err().contains("16..=2048"));
        assert!(non_negative("nan").unwrap_err().contains("finite"));
        assert!(non_negative("-1").is_err());
        assert!(probability("1.5").unwrap_err().contains("[0, 1]"));
        assert!(finite("inf").is_err());
        assert_eq!(finite("-2.5"), Ok(-2.5));
        assert!(threads("0").is_err());
        assert!(positive("0").is_err());
        assert!(positive("inf").is_err());
        assert_eq!(positive("0.5"), Ok(0.5));
        assert!(attempts("0").is_err());
    }
}
