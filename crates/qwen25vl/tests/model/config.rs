//! The three `config.json` layouts (hub flat, transformers 4.57, transformers 5) agree, and a
//! missing field is named.

use qwen25vl::Config;

use crate::common;
use crate::support::read_json;

#[test]
fn three_config_layouts_agree() {
    let dir = common::upstream_tiny();
    let hub = Config::from_path(&dir.join("config.json")).unwrap();
    let v5 = Config::from_path(&dir.join("config.transformers5.json")).unwrap();
    // transformers 4.57 layout: nested text_config with rope_scaling, vision in_channels.
    let raw = read_json(&dir.join("config.json"));
    let mut text = serde_json::Map::new();
    let mut top = serde_json::Map::new();
    for (k, v) in raw.as_object().unwrap() {
        match k.as_str() {
            "vision_config" => {
                let mut vc = v.as_object().unwrap().clone();
                let c = vc.remove("in_chans").unwrap();
                vc.insert("in_channels".into(), c);
                top.insert(k.clone(), serde_json::Value::Object(vc));
            }
            "image_token_id"
            | "video_token_id"
            | "vision_start_token_id"
            | "vision_end_token_id"
            | "tie_word_embeddings" => {
                top.insert(k.clone(), v.clone());
            }
            "rope_scaling" => {
                let mut rs = v.as_object().unwrap().clone();
                rs.insert("rope_type".into(), "default".into());
                rs.insert("type".into(), "default".into());
                text.insert(k.clone(), serde_json::Value::Object(rs));
            }
            _ => {
                text.insert(k.clone(), v.clone());
            }
        }
    }
    top.insert("text_config".into(), serde_json::Value::Object(text));
    let v457 = Config::from_value(&serde_json::Value::Object(top)).unwrap();
    assert_eq!(hub.text.mrope_section, vec![2, 3, 3]);
    assert_eq!(hub.vision, v5.vision);
    assert_eq!(hub.vision, v457.vision);
    assert_eq!(hub.text, v457.text);
    let mut t5 = v5.text.clone();
    t5.max_position_embeddings = hub.text.max_position_embeddings;
    assert_eq!(hub.text, t5);
    assert_eq!(hub.image_token_id, v5.image_token_id);
}

#[test]
fn config_missing_field_is_named() {
    let dir = common::upstream_tiny();
    let mut raw = read_json(&dir.join("config.json"));
    raw.as_object_mut().unwrap().remove("num_key_value_heads");
    let err = Config::from_value(&raw).unwrap_err().to_string();
    assert!(err.contains("num_key_value_heads"), "{err}");
    raw = read_json(&dir.join("config.json"));
    raw["vision_config"]
        .as_object_mut()
        .unwrap()
        .remove("window_size");
    let err = Config::from_value(&raw).unwrap_err().to_string();
    assert!(err.contains("window_size"), "{err}");
}
