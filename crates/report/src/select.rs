//! Which steps of a long episode the page shows: every stop, the first and the last state, and
//! evenly spaced steps in between, at most a given number.

use std::collections::BTreeSet;

/// Indices in `0..=actions` (state `i` is the observation before action `i`; state `actions`
/// the final one) to show, ascending: the states at which the agent stopped (`stops`), state 0
/// and the last state first, then evenly spaced states until `cap` are chosen. When the stops
/// alone exceed `cap`, the first `cap` of them are kept.
pub fn shown_steps(actions: usize, stops: &[usize], cap: usize) -> Vec<usize> {
    let total = actions + 1;
    if total <= cap {
        return (0..total).collect();
    }
    let mut keep: BTreeSet<usize> = BTreeSet::new();
    for &i in [0, actions].iter().chain(stops) {
        if keep.len() < cap && i < total {
            keep.insert(i);
        }
    }
    // Fill with evenly spaced states (a finer grid each round) until the cap.
    let mut parts = 2;
    while keep.len() < cap {
        for k in 1..parts {
            let i = k * actions / parts;
            if keep.len() < cap {
                keep.insert(i);
            }
        }
        if parts > total {
            break;
        }
        parts *= 2;
    }
    keep.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_stops_ends_and_spreads_the_rest() {
        assert_eq!(shown_steps(3, &[3], 10), vec![0, 1, 2, 3]);
        let s = shown_steps(500, &[120, 499], 12);
        assert_eq!(s.len(), 12);
        for must in [0, 120, 499, 500] {
            assert!(s.contains(&must), "{must} in {s:?}");
        }
        assert!(s.windows(2).all(|w| w[0] < w[1]));
        // Spread: no gap wider than a quarter of the episode.
        assert!(s.windows(2).all(|w| w[1] - w[0] <= 125), "{s:?}");
        let many: Vec<usize> = (1..50).collect();
        assert_eq!(shown_steps(100, &many, 5).len(), 5);
    }
}
