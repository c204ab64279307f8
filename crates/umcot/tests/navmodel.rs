//! The policy network's checkpoints and bases: what a directory must hold, and clear errors.

use candle_core::Device;
use umcot::navmodel::{ModelSpec, NavModel};

#[test]
fn a_missing_base_adapter_is_named() {
    let spec = ModelSpec {
        base_adapter: Some("/nonexistent/tiny_domain".into()),
        ..ModelSpec::tiny(0)
    };
    let e = NavModel::new(&spec, &Device::Cpu).err().expect("must fail");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("model.base_adapter") && msg.contains("/nonexistent/tiny_domain"),
        "{msg}"
    );
}

/// The enums keep the strings of the spec files saved before them: old files load, and a
/// written spec says what it always said.
#[test]
fn spec_files_keep_their_strings() {
    use umcot::navmodel::{Init, ModelDtype, Preset};
    let text = r#"{"preset": "dir", "model_dir": "/m", "seed": 1, "image_side": 448, "lora_r": 32,
        "lora_alpha": 64.0, "lora_dropout": 0.05, "dtype": "bf16", "new_rows_noise": 0.0,
        "lora_vision": false, "base_adapter": null, "init": "hf"}"#;
    let spec: ModelSpec = serde_json::from_str(text).unwrap();
    assert_eq!(
        (spec.preset, spec.dtype, spec.init),
        (Preset::Dir, ModelDtype::Bf16, Init::Hf)
    );
    let back = serde_json::to_value(&spec).unwrap();
    assert_eq!(back["preset"], "dir");
    assert_eq!(back["dtype"], "bf16");
    assert_eq!(back["init"], "hf");
    let tiny = serde_json::to_value(ModelSpec::tiny(0)).unwrap();
    assert_eq!(
        (&tiny["preset"], &tiny["dtype"], &tiny["init"]),
        (&"tiny".into(), &"f32".into(), &"fan_in".into())
    );
    assert_eq!(Preset::Tiny.to_string(), "tiny");
    assert_eq!(ModelDtype::F16.to_string(), "f16");
    assert_eq!(Init::FanIn.to_string(), "fan_in");
    for bad in [
        text.replace("\"bf16\"", "\"bfloat16\""),
        text.replace("\"hf\"", "\"xavier\""),
        text.replace("\"dir\"", "\"hub\""),
    ] {
        let e = serde_json::from_str::<ModelSpec>(&bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown variant"), "{e}");
    }
}

/// A base named by a relative path is recorded by its absolute one, so a checkpoint of the
/// policy loads from any working directory (the shipped base, relative to this crate).
#[test]
fn a_relative_base_is_recorded_absolute() {
    let rel = std::path::Path::new("../../assets/perception_base");
    assert!(rel.is_relative() && rel.join("adapter_model.safetensors").is_file());
    let spec = ModelSpec {
        image_side: 56,
        base_adapter: Some(rel.into()),
        ..ModelSpec::tiny(0)
    };
    let model = NavModel::new(&spec, &Device::Cpu).unwrap();
    let recorded = model.spec.base_adapter.clone().unwrap();
    assert!(recorded.is_absolute(), "{}", recorded.display());
    assert_eq!(
        recorded.canonicalize().unwrap(),
        rel.canonicalize().unwrap()
    );
    assert!(
        model.spec.same_model(&spec),
        "the run's own config still matches"
    );
}
