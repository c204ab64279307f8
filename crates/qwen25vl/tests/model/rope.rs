//! The M-RoPE position indices of a prompt with an image (`get_rope_index`).

use qwen25vl::rope::get_rope_index;
use qwen25vl::Config;

use crate::common;

#[test]
fn rope_index_worked_example() {
    let dir = common::upstream_tiny();
    let cfg = Config::from_path(&dir).unwrap();
    let mut ids = vec![1, 2, 3, cfg.vision_start_token_id];
    ids.extend(std::iter::repeat_n(cfg.image_token_id, 40));
    ids.extend([cfg.vision_end_token_id, 7, 8, 9]);
    let r = get_rope_index(&ids, None, &[[1, 10, 16]], &cfg).unwrap();
    assert_eq!(&r.pos[0][..4], &[0, 1, 2, 3]);
    assert!(r.pos[0][4..44].iter().all(|&x| x == 4));
    assert_eq!(r.pos[1][4..44].iter().max(), Some(&8));
    assert_eq!(r.pos[2][4..44].iter().max(), Some(&11));
    assert_eq!(r.pos[0][44], 12);
    assert_eq!(*r.pos[2].last().unwrap(), 15);
    assert_eq!(r.rope_delta, -32);
    let e = get_rope_index(&ids, None, &[], &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("image"), "{e}");
}
