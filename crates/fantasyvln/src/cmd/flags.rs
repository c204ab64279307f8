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
    }
}
