//! openpi's wire format: msgpack maps whose numpy arrays are maps
//! `{__ndarray__: true, data: <bytes>, dtype: <numpy dtype.str>, shape: [..]}`
//! (`openpi_client.msgpack_numpy`; it writes those four keys as msgpack *bin*, other keys as
//! str). Decoding accepts either key type; encoding writes arrays exactly as openpi does.
//!
//! The file `step` holds the request and reply of one policy step, shared by the WebSocket and
//! `POST /act`; this one the msgpack and numpy encoding.

use anyhow::{bail, Context, Result};
use image::RgbImage;
use rmpv::Value;

mod step;

pub use step::{
    decode_b64_image, encode_b64_png, observation, StepReply, StepRequest, MAX_INSTRUCTION,
    MAX_SESSION_ID,
};

/// Nesting depth a request may have (an observation needs 4).
const MAX_DEPTH: usize = 32;

/// Decodes one msgpack value.
pub fn unpack(bytes: &[u8]) -> Result<Value> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH)
        .context("the frame is not msgpack")?;
    anyhow::ensure!(rd.is_empty(), "{} bytes follow the msgpack value", rd.len());
    Ok(v)
}

/// Encodes one msgpack value.
pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

/// The value under `key` of a map whose keys are str or bin.
pub fn get<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    map.as_map()?.iter().find_map(|(k, v)| {
        let hit = match k {
            Value::String(s) => s.as_str() == Some(key),
            Value::Binary(b) => b.as_slice() == key.as_bytes(),
            _ => false,
        };
        hit.then_some(v)
    })
}

/// A string, from a msgpack str or bin holding UTF-8.
fn text(v: &Value) -> Option<&str> {
    match v {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// An array as openpi packs it (the four keys as bin).
pub fn ndarray(data: Vec<u8>, dtype: &str, shape: &[usize]) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A decoded array: raw bytes, dtype string, shape.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    /// C-order bytes.
    pub data: Vec<u8>,
    /// numpy `dtype.str`.
    pub dtype: String,
    /// Shape.
    pub shape: Vec<usize>,
}

/// Decodes an openpi array map; `Ok(None)` when `v` is not one.
pub fn decode_ndarray(v: &Value) -> Result<Option<Array>> {
    let Some(flag) = get(v, "__ndarray__") else {
        return Ok(None);
    };
    anyhow::ensure!(flag.as_bool() == Some(true), "__ndarray__ is not true");
    let data = match get(v, "data") {
        Some(Value::Binary(b)) => b.clone(),
        _ => bail!("the array has no bytes under \"data\""),
    };
    let dtype = get(v, "dtype")
        .and_then(text)
        .context("the array has no \"dtype\" string")?
        .to_string();
    let shape = get(v, "shape")
        .and_then(|s| s.as_array())
        .context("the array has no \"shape\" list")?
        .iter()
        .map(|d| d.as_u64().map(|d| d as usize))
        .collect::<Option<Vec<_>>>()
        .context("the array's shape holds a non-integer")?;
    Ok(Some(Array { data, dtype, shape }))
}

/// An image from a `HxWx3` `uint8` array with sides at most `max_side`.
pub fn array_image(a: &Array, max_side: usize) -> Result<RgbImage> {
    lhvln::remote::NdArray {
        ndarray: true,
        data: a.data.clone(),
        dtype: a.dtype.clone(),
        shape: a.shape.clone(),
    }
    .to_image(max_side)
}

/// An image as an openpi `uint8` array.
pub fn image_ndarray(img: &RgbImage) -> Value {
    ndarray(
        img.as_raw().clone(),
        "|u1",
        &[img.height() as usize, img.width() as usize, 3],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use lhvln::Views;

    /// Three small views, told apart by their red channel.
    pub(super) fn views() -> Views {
        let f = |c: u8| RgbImage::from_fn(4, 3, |x, y| image::Rgb([c, x as u8, y as u8]));
        Views {
            left: f(1),
            front: f(2),
            right: f(3),
        }
    }

    /// openpi writes the array keys as bin and `dtype.str`; both key kinds decode.
    #[test]
    fn numpy_encoding_both_ways() {
        let v = image_ndarray(&views().front);
        let bytes = pack(&v);
        // fixmap of 4, then bin8 "__ndarray__" (0xc4 0x0b), as msgpack-python writes bytes keys.
        assert_eq!(&bytes[..3], &[0x84, 0xc4, 0x0b]);
        let a = decode_ndarray(&unpack(&bytes).unwrap()).unwrap().unwrap();
        assert_eq!(a.shape, vec![3, 4, 3]);
        assert_eq!(a.dtype, "|u1");
        assert_eq!(array_image(&a, 8).unwrap(), views().front);
        // str keys (a client that writes them so) decode too.
        let s = Value::Map(vec![
            (Value::from("__ndarray__"), Value::Boolean(true)),
            (Value::from("data"), Value::Binary(vec![9; 12])),
            (Value::from("dtype"), Value::from("<u1")),
            (
                Value::from("shape"),
                Value::Array(vec![2u64.into(), 2u64.into(), 3u64.into()]),
            ),
        ]);
        let a = decode_ndarray(&s).unwrap().unwrap();
        assert_eq!(array_image(&a, 8).unwrap().get_pixel(1, 1).0, [9, 9, 9]);
        assert!(decode_ndarray(&Value::from(3)).unwrap().is_none());
    }
}
