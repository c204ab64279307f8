//! Mirror augmentation: a sample seen in the mirror image of its house.
//!
//! Flipping every view horizontally, swapping the left and right views and swapping the
//! `turn_left` and `turn_right` actions gives the expert's chunk in the mirrored house: the
//! simulator's views sit symmetrically about the heading and its turns are of equal angle, and
//! LH-VLN instructions name objects and rooms, never sides. The mirrored sample has no
//! reasoning (the T-CoT text and the VAR tokens of the future views describe the unmirrored
//! house), so it trains the non-CoT branch only. It doubles the houses the policy sees and
//! takes away a side bias that a store of a few dozen houses can teach.

use image::RgbImage;
use lhvln::Action;

use crate::store::{ImageRef, Sample};

/// Appended to a stored image's hash to name its mirror image in the frame caches.
pub const MIRROR_KEY: &str = "~mirror";

/// The action of the mirrored world: left and right turns swap.
pub fn mirror_action(a: Action) -> Action {
    match a {
        Action::TurnLeft => Action::TurnRight,
        Action::TurnRight => Action::TurnLeft,
        other => other,
    }
}

/// The view of the mirrored world: the image flipped left to right.
pub fn mirror_image(img: &RgbImage) -> RgbImage {
    image::imageops::flip_horizontal(img)
}

/// The stored image a frame key names, and whether the frame is its mirror image.
pub fn base_key(key: &str) -> (&str, bool) {
    match key.strip_suffix(MIRROR_KEY) {
        Some(base) => (base, true),
        None => (key, false),
    }
}

fn mirrored_ref(r: &ImageRef) -> ImageRef {
    ImageRef {
        hash: format!("{}{MIRROR_KEY}", r.hash),
        src: r.src.clone(),
    }
}

/// The sample in the mirrored house: history frames mirrored in order, the current views
/// mirrored with left and right swapped, the turns swapped, no reasoning (non-CoT only). Its
/// image hashes carry [`MIRROR_KEY`]: they name frames to be made with [`mirror_image`], not
/// files of the store.
pub fn mirrored(sample: &Sample) -> Sample {
    let mut current: Vec<ImageRef> = sample.current.iter().map(mirrored_ref).collect();
    current.reverse();
    Sample {
        slice_id: format!("{}-mirror", sample.slice_id),
        history: sample.history.iter().map(mirrored_ref).collect(),
        current,
        future: Vec::new(),
        actions: sample.actions.iter().map(|&a| mirror_action(a)).collect(),
        tcot: None,
        tcot_error: None,
        vcot: None,
        ..sample.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Mode;

    fn img_ref(h: &str) -> ImageRef {
        ImageRef {
            hash: h.into(),
            src: format!("task/x/{h}.png"),
        }
    }

    fn sample() -> Sample {
        Sample {
            slice_id: "s-0-5".into(),
            base_id: "s-0-5".into(),
            split: "train".into(),
            task_dir: "task/x".into(),
            scene: "00000-x".into(),
            instruction: "Find the bed in the living room".into(),
            offset: 0,
            aug: 0,
            history: vec![img_ref("h0"), img_ref("h1")],
            current: vec![img_ref("l"), img_ref("f"), img_ref("r")],
            future: vec![img_ref("u")],
            actions: vec![
                Action::TurnLeft,
                Action::MoveForward,
                Action::TurnRight,
                Action::Stop,
            ],
            stop_count: 1,
            current_folder: "3_move_forward_for_bed".into(),
            end_folder: "7_stop_for_bed".into(),
            tcot: Some("The bed is on the left.".into()),
            tcot_error: None,
            vcot: Some(vec![vec![1, 2, 3]]),
        }
    }

    /// The mirrored sample swaps the side views and the turns, keeps the prompt, drops the
    /// reasoning, and mirroring twice names the original frames again.
    #[test]
    fn mirrored_sample_swaps_sides_and_turns() {
        let s = sample();
        let m = mirrored(&s);
        let keys: Vec<&str> = m.images().map(|r| r.hash.as_str()).collect();
        assert_eq!(
            keys,
            ["h0~mirror", "h1~mirror", "r~mirror", "f~mirror", "l~mirror"]
        );
        assert_eq!(
            m.actions,
            [
                Action::TurnRight,
                Action::MoveForward,
                Action::TurnLeft,
                Action::Stop
            ]
        );
        assert_eq!(m.prompt(Mode::NonCot), s.prompt(Mode::NonCot));
        assert_eq!(m.modes(), [Mode::NonCot]);
        assert_eq!(base_key("r~mirror"), ("r", true));
        assert_eq!(base_key("r"), ("r", false));
        let back: Vec<Action> = m.actions.iter().map(|&a| mirror_action(a)).collect();
        assert_eq!(back, s.actions);
    }

    /// The mirror image is the view flipped left to right (and its own inverse).
    #[test]
    fn mirror_image_flips_columns() {
        let img = RgbImage::from_fn(3, 2, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let m = mirror_image(&img);
        for y in 0..2 {
            for x in 0..3 {
                assert_eq!(m.get_pixel(x, y), img.get_pixel(2 - x, y));
            }
        }
        assert_eq!(mirror_image(&m), img);
    }
}
